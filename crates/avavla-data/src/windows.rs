//! Training windows for truncated BPTT: `T` consecutive POLICY steps of one episode, one
//! step every `L_c` frames exactly as the policy runs at inference (it executes a whole
//! chunk open loop, then observes again).
//!
//! Each step carries its frame's images and state, its instruction, and its chunk target:
//! the `L_c` actions starting at that frame. Near the episode end the target is padded by
//! repeating the last action, and `mask` is false for the padded entries, so the loss can
//! ignore them while the tensor shapes stay fixed.
//!
//! Window starts (documented choice): by default only starts `s` at which every one of the
//! `T` steps has a real frame, `s + (T - 1) L_c <= len - 1`, every `start_stride` frames;
//! episodes shorter than `(T - 1) L_c + 1` frames give no window. With
//! [`WindowConfig::allow_partial`] every `s` in `[0, len - 1]` is a start and steps past
//! the end come back with `valid = false`, an all-false mask, and the last frame's
//! observation (so shapes stay fixed). [`WindowConfig::max_start`] caps `s` (a policy that
//! must see an episode's first frames, e.g. a memory task's cue, trains on windows that
//! start within them). Shuffling is a pure function of
//! `(seed, epoch)`: ChaCha8 seeded with `seed`, stream `epoch`.

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::{DataError, Result};
use crate::lerobot::reader::{Dataset, RgbImage};

/// How windows are cut; every field may be left out of a config file.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WindowConfig {
    /// Policy steps per window, `T` (paper: 4).
    pub steps: usize,
    /// Frames per policy step and actions per chunk target, `L_c` (OFT: 8).
    pub chunk: usize,
    /// Distance in frames between consecutive window starts.
    pub start_stride: usize,
    /// Also start windows whose last steps run past the episode end (masked).
    pub allow_partial: bool,
    /// Latest frame a window may start at; `None`: no limit.
    pub max_start: Option<usize>,
    /// Seed of the per-epoch shuffle.
    pub seed: u64,
}

impl Default for WindowConfig {
    fn default() -> Self {
        WindowConfig {
            steps: 4,
            chunk: 8,
            start_stride: 1,
            allow_partial: false,
            max_start: None,
            seed: 0,
        }
    }
}

/// A window by position: episode `episode` (an index into [`Dataset::episodes`]) starting
/// at frame `start`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct WindowRef {
    pub episode: usize,
    pub start: usize,
}

/// One policy step of a window.
#[derive(Debug, Clone, PartialEq)]
pub struct WindowStep {
    /// Frame of the observation (the last frame for a step past the end).
    pub frame: usize,
    /// False for a step past the episode end (only with `allow_partial`).
    pub valid: bool,
    pub task_index: usize,
    pub instruction: String,
    /// One image per camera, feature-map order; empty if the dataset was opened without images.
    pub images: Vec<RgbImage>,
    pub state: Vec<f32>,
    /// `chunk * action_dim` raw (unnormalised) actions, frame-major.
    pub actions: Vec<f32>,
    /// `chunk` entries, false where `actions` is padding.
    pub mask: Vec<bool>,
}

/// `T` consecutive policy steps of one episode.
#[derive(Debug, Clone, PartialEq)]
pub struct Window {
    /// The dataset's `episode_index`.
    pub episode_index: u64,
    pub start: usize,
    pub steps: Vec<WindowStep>,
}

/// Enumerates, shuffles, batches and loads training windows of one dataset.
pub struct WindowSampler<'a> {
    dataset: &'a Dataset,
    config: WindowConfig,
    windows: Vec<WindowRef>,
}

impl<'a> WindowSampler<'a> {
    pub fn new(dataset: &'a Dataset, config: WindowConfig) -> Result<Self> {
        if config.steps == 0 || config.chunk == 0 || config.start_stride == 0 {
            return Err(DataError::input(
                "window config",
                format!("steps, chunk and start_stride must be positive, got {config:?}"),
            ));
        }
        let span = (config.steps - 1) * config.chunk;
        let mut windows = Vec::new();
        for (e, ep) in dataset.episodes.iter().enumerate() {
            let last_start = if config.allow_partial {
                ep.frames.checked_sub(1)
            } else {
                ep.frames.checked_sub(span + 1)
            };
            let last_start = last_start.map(|l| config.max_start.map_or(l, |cap| l.min(cap)));
            if let Some(last) = last_start {
                windows.extend(
                    (0..=last)
                        .step_by(config.start_stride)
                        .map(|start| WindowRef { episode: e, start }),
                );
            }
        }
        Ok(WindowSampler {
            dataset,
            config,
            windows,
        })
    }

    pub fn config(&self) -> &WindowConfig {
        &self.config
    }

    /// Number of windows in one epoch.
    pub fn len(&self) -> usize {
        self.windows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.windows.is_empty()
    }

    /// All windows in canonical order (episode, then start).
    pub fn windows(&self) -> &[WindowRef] {
        &self.windows
    }

    /// The windows of `epoch` in shuffled order; the same `(seed, epoch)` always gives the
    /// same order.
    pub fn epoch_order(&self, epoch: u64) -> Vec<WindowRef> {
        let mut rng = ChaCha8Rng::seed_from_u64(self.config.seed);
        rng.set_stream(epoch);
        let mut order = self.windows.clone();
        order.shuffle(&mut rng);
        order
    }

    /// The shuffled windows of `epoch` cut into batches of `batch_size`; the last, shorter
    /// batch is dropped when `drop_last`.
    pub fn batches(
        &self,
        epoch: u64,
        batch_size: usize,
        drop_last: bool,
    ) -> Result<Vec<Vec<WindowRef>>> {
        if batch_size == 0 {
            return Err(DataError::input(
                "window batches",
                "batch_size must be positive",
            ));
        }
        Ok(self
            .epoch_order(epoch)
            .chunks(batch_size)
            .filter(|b| !drop_last || b.len() == batch_size)
            .map(<[WindowRef]>::to_vec)
            .collect())
    }

    /// The frame each policy step of window `w` observes (the last frame for steps past
    /// the episode's end); empty for a window outside the dataset.
    pub fn frames(&self, w: WindowRef) -> Vec<usize> {
        let Some(last) = self
            .dataset
            .episodes
            .get(w.episode)
            .and_then(|e| e.frames.checked_sub(1))
        else {
            return Vec::new();
        };
        (0..self.config.steps)
            .map(|t| (w.start + t * self.config.chunk).min(last))
            .collect()
    }

    /// Materialises one window (decodes its images).
    pub fn load(&self, w: WindowRef) -> Result<Window> {
        let ep = self.dataset.episodes.get(w.episode).ok_or_else(|| {
            DataError::input(
                "window",
                format!(
                    "episode position {} out of range (dataset has {})",
                    w.episode,
                    self.dataset.episodes.len()
                ),
            )
        })?;
        if w.start >= ep.frames {
            return Err(DataError::input(
                "window",
                format!(
                    "start {} past the end of episode {} ({} frames)",
                    w.start, ep.index, ep.frames
                ),
            ));
        }
        let (lc, dim) = (self.config.chunk, ep.action_dim);
        let last = ep.frames - 1;
        let frames = self.frames(w);
        let mut images = match ep.has_images() {
            true => ep.images_of(&frames)?.into_iter(),
            false => Vec::new().into_iter(),
        };
        let mut steps = Vec::with_capacity(self.config.steps);
        for (t, &frame) in frames.iter().enumerate() {
            let at = w.start + t * lc;
            let valid = at <= last;
            let mut actions = Vec::with_capacity(lc * dim);
            let mut mask = Vec::with_capacity(lc);
            for j in 0..lc {
                let real = valid && at + j <= last;
                actions.extend_from_slice(ep.action((at + j).min(last)));
                mask.push(real);
            }
            let task_index = ep.task_indices[frame];
            steps.push(WindowStep {
                frame,
                valid,
                task_index,
                instruction: self.dataset.tasks[task_index].clone(),
                images: images.next().unwrap_or_default(),
                state: ep.state(frame).to_vec(),
                actions,
                mask,
            });
        }
        Ok(Window {
            episode_index: ep.index,
            start: w.start,
            steps,
        })
    }

    /// Materialises a batch of windows.
    pub fn load_batch(&self, refs: &[WindowRef]) -> Result<Vec<Window>> {
        refs.iter().map(|&w| self.load(w)).collect()
    }
}
