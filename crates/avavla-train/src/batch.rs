//! Training windows -> tensors.
//!
//! [`PreparedData`] is built once per run: it checks the dataset against the model
//! (cameras, image size, state and action widths), puts the frames in a [`FrameStore`]
//! (decoded once to u8 CHW at the model's size: all up front when they fit
//! `data.frame_cache_mb`, else streamed through a bounded cache by decoding threads that
//! run ahead of the trainer), tokenises each task's prompt once, and keeps the q01/q99
//! statistics. A [`Batcher`] over it cuts
//! the windows with the data crate's `WindowSampler` (`T` policy steps `L_c` frames apart,
//! chunk targets padded and masked at the episode end) and turns a batch of windows into
//! one [`StepBatch`] per policy step: pixels in [0, 1], normalised proprio, left-padded
//! prompt ids, normalised chunk targets and their masks. With `data.random_crop`, each
//! window's camera images are cropped as OpenVLA-OFT's training augmentation does (a
//! random square of `data.crop_area` of the image, resized back to the model's size), the
//! same crop for every step of the window, drawn from `(seed, micro-batch index)` so that a
//! resumed run sees the same crops.
//!
//! Which windows a micro-batch holds is a pure function of (seed, micro-batch index): the
//! stream of windows is epoch after epoch, each epoch shuffled by `(seed, epoch)`
//! (`WindowSampler::epoch_order`), and micro-batch `i` is positions `[i B, (i + 1) B)` of
//! that stream. A resumed run therefore needs no sampler state beyond the step count.

use avavla_data::{
    Dataset, RgbImage, UnnormStatistics, Window, WindowConfig, WindowRef, WindowSampler,
};
use avavla_model::processor::{self, ItemInputs};
use avavla_model::vla::StepInputs;
use avavla_model::{PolicyProcessor, PromptTokenizer, VlaConfig};
use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::config::DataConfig;
use crate::error::{Result, TrainError};
use crate::frames::{without_cameras, Frame, FrameStats, FrameStore};
use crate::grounding::{self, GroundingConfig, GroundingTargets, PatchLabeller};

/// One policy step of a batch of windows, as model inputs and loss targets.
#[derive(Debug, Clone)]
pub struct StepBatch {
    pub inputs: StepInputs,
    /// (B, L_c, D) normalised chunk targets A_GT^t.
    pub target: Tensor,
    /// (B, L_c) 1.0 where the target action is real, 0.0 where it is end-of-episode padding.
    pub mask: Tensor,
    /// (B,) 1.0 where the step has a real observation (always, unless `allow_partial`).
    pub valid: Tensor,
    /// Number of 1.0 entries in `mask` and in `valid`.
    pub mask_count: usize,
    pub valid_count: usize,
    /// The colour-word grounding targets, when the run has that loss.
    pub grounding: Option<GroundingTargets>,
}

/// `T` consecutive policy steps of `B` windows.
#[derive(Debug, Clone)]
pub struct WindowBatch {
    pub steps: Vec<StepBatch>,
}

impl WindowBatch {
    pub fn batch_size(&self) -> usize {
        self.steps.first().map_or(0, |s| s.inputs.prompt_lens.len())
    }
}

/// A dataset made ready for training (see the module docs).
pub struct PreparedData {
    /// The dataset without its cameras (windows are cut from this one).
    meta: Dataset,
    frames: FrameStore,
    /// Prompt token ids per task index.
    prompts: Vec<Vec<u32>>,
    /// The state normalisation and the action targets' (the model's processor).
    processor: PolicyProcessor,
    /// The grounding loss's labeller and the colours each task's instruction names.
    grounding: Option<(PatchLabeller, Vec<Vec<usize>>)>,
    /// The model's config (what [`processor::step_inputs`] builds inputs for).
    model: VlaConfig,
    pad: u32,
    device: Device,
}

impl PreparedData {
    pub fn new(
        dataset: &Dataset,
        model: &VlaConfig,
        tokenizer: &PromptTokenizer,
        stats: UnnormStatistics,
        grounding: Option<&GroundingConfig>,
        data: &DataConfig,
        device: &Device,
    ) -> Result<Self> {
        check_dataset(dataset, model)?;
        let grounding = grounding.map(|g| {
            let labeller = PatchLabeller::new(g);
            let named = dataset.tasks.iter().map(|t| labeller.named(t)).collect();
            (labeller, named)
        });
        let prompts = dataset
            .tasks
            .iter()
            .map(|t| tokenizer.encode_instruction(t))
            .collect::<avavla_model::Result<Vec<_>>>()?;
        let frames = FrameStore::new(
            dataset,
            model.image_size,
            data.frame_cache_mb.saturating_mul(1 << 20),
            data.decode_workers,
        )?;
        let meta = without_cameras(dataset);
        Ok(PreparedData {
            meta,
            frames,
            prompts,
            processor: PolicyProcessor::new(model, Some(stats))?,
            grounding,
            model: model.clone(),
            pad: tokenizer.pad,
            device: device.clone(),
        })
    }

    /// What the frame store has done so far.
    pub fn frame_stats(&self) -> FrameStats {
        self.frames.stats()
    }

    /// Bytes of one decoded frame (every camera).
    pub fn frame_bytes(&self) -> usize {
        let m = &self.model;
        m.cameras.len() * 3 * m.image_size * m.image_size
    }

    /// When streaming, that `data.frame_cache_mb` holds the micro-batches decoded ahead
    /// (`data.prefetch_batches` of `batch_size` windows of `steps`) and the one in use.
    pub fn check_frame_budget(
        &self,
        data: &DataConfig,
        batch_size: usize,
        steps: usize,
    ) -> Result<()> {
        if !self.frames.stats().streaming {
            return Ok(());
        }
        let ahead = (data.prefetch_batches + 1) * batch_size * steps;
        crate::frames::budget_bytes(data.frame_cache_mb, ahead * self.frame_bytes()).map(|_| ())
    }

    /// A batcher cutting windows of `steps` policy steps where `data` lets them start.
    pub fn batcher(&self, steps: usize, data: &DataConfig, seed: u64) -> Result<Batcher<'_>> {
        let sampler = WindowSampler::new(
            &self.meta,
            WindowConfig {
                steps,
                chunk: self.model.chunk_len,
                start_stride: data.start_stride,
                allow_partial: data.allow_partial,
                max_start: data.max_start,
                seed,
            },
        )?;
        if sampler.is_empty() {
            let longest = self
                .meta
                .episodes
                .iter()
                .map(|e| e.frames)
                .max()
                .unwrap_or(0);
            return Err(TrainError::mismatch(
                format!("dataset {}", self.meta.root.display()),
                format!(
                    "no training window: a window of T = {steps} steps {} frames apart needs \
                     episodes of at least {} frames, the longest has {longest} \
                     (use a smaller window or data.allow_partial = true)",
                    self.model.chunk_len,
                    (steps - 1) * self.model.chunk_len + 1
                ),
            ));
        }
        Ok(Batcher {
            data: self,
            sampler,
            epoch: None,
            crop: data.random_crop.then_some(data.crop_area),
            seed,
            prefetch: data.prefetch_batches as u64,
            prefetched: None,
        })
    }
}

/// Cuts and converts training windows; see the module docs for the sampling order.
pub struct Batcher<'a> {
    data: &'a PreparedData,
    sampler: WindowSampler<'a>,
    /// The most recent epoch's shuffled order.
    epoch: Option<(u64, Vec<WindowRef>)>,
    /// Area of the random crop, if the run has it.
    crop: Option<f64>,
    seed: u64,
    /// Micro-batches whose frames are asked for ahead of the one loaded.
    prefetch: u64,
    /// The last micro-batch index prefetched, and its batch size.
    prefetched: Option<(u64, usize)>,
}

impl Batcher<'_> {
    pub fn windows_per_epoch(&self) -> usize {
        self.sampler.len()
    }

    /// The windows of micro-batch `index` (0-based over the whole run).
    pub fn micro_batch(&mut self, index: u64, batch_size: usize) -> Vec<WindowRef> {
        let n = self.sampler.len() as u64;
        (0..batch_size as u64)
            .map(|j| {
                let pos = index * batch_size as u64 + j;
                let epoch = pos / n;
                if self.epoch.as_ref().is_none_or(|(e, _)| *e != epoch) {
                    self.epoch = Some((epoch, self.sampler.epoch_order(epoch)));
                }
                let (_, order) = self.epoch.as_ref().expect("set above");
                order[(pos % n) as usize]
            })
            .collect()
    }

    /// Asks the frame store for the frames of the micro-batches after `index`.
    fn prefetch_after(&mut self, index: u64, batch_size: usize) {
        let from = match self.prefetched {
            Some((last, b)) if b == batch_size && last > index => last + 1,
            _ => index + 1,
        };
        for i in from..=index + self.prefetch {
            for w in self.micro_batch(i, batch_size) {
                self.data
                    .frames
                    .prefetch(i, w.episode, self.sampler.frames(w));
            }
        }
        self.prefetched = Some((index + self.prefetch, batch_size));
    }

    /// Every step's frame of each window of micro-batch `index`, randomly cropped when the
    /// run has that augmentation (the index draws the crops).
    fn window_frames(
        &self,
        index: u64,
        refs: &[WindowRef],
        windows: &[Window],
    ) -> Result<Vec<Vec<Frame>>> {
        let d = self.data;
        let mut frames: Vec<Vec<Frame>> = Vec::with_capacity(refs.len());
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
        rng.set_stream(index);
        for (j, (w, r)) in windows.iter().zip(refs).enumerate() {
            let at: Vec<usize> = w.steps.iter().map(|s| s.frame).collect();
            let mut got = d.frames.get(r.episode, &at)?;
            if let Some(area) = self.crop {
                let boxes: Vec<CropBox> = (0..d.model.cameras.len())
                    .map(|_| CropBox::random(&mut rng, d.model.image_size, area))
                    .collect();
                for f in &mut got {
                    *f = std::sync::Arc::new(d.crop(f, &boxes, (r.episode, j))?);
                }
            }
            frames.push(got);
        }
        Ok(frames)
    }

    /// The tensors of micro-batch `index`, whose windows are `refs`
    /// ([`Self::micro_batch`]); the index draws the random crops.
    pub fn load(&mut self, index: u64, refs: &[WindowRef]) -> Result<WindowBatch> {
        self.data.frames.now_at(index);
        self.prefetch_after(index, refs.len());
        let d = self.data;
        let windows = self.sampler.load_batch(refs)?;
        let frames = self.window_frames(index, refs, &windows)?;
        let b = windows.len();
        let t_steps = self.sampler.config().steps;
        let m = &d.model;
        let (s, cams, lc, dim) = (m.image_size, m.cameras.len(), m.chunk_len, m.action_dim);
        let per_frame = cams * 3 * s * s;
        let mut steps = Vec::with_capacity(t_steps);
        for t in 0..t_steps {
            let mut states = Vec::with_capacity(b);
            let mut target = Vec::with_capacity(b * lc * dim);
            let mut mask = Vec::with_capacity(b * lc);
            let mut valid = Vec::with_capacity(b);
            let mut labels = Vec::new();
            let mut named = Vec::with_capacity(b);
            for (w, got) in windows.iter().zip(&frames) {
                let (step, frame) = (&w.steps[t], &got[t][..per_frame]);
                if let Some((labeller, per_task)) = &d.grounding {
                    let n = &per_task[step.task_index];
                    labels.extend(labeller.labels(frame, s, m.patch_size, n));
                    named.push(n.clone());
                }
                let mut state = step.state.clone();
                d.processor.state(&mut state)?;
                states.push(state);
                let mut actions = step.actions.clone();
                d.processor.normalize_actions(&mut actions)?;
                target.extend(actions);
                mask.extend(step.mask.iter().map(|&m| if m { 1f32 } else { 0.0 }));
                valid.push(if step.valid { 1f32 } else { 0.0 });
            }
            let items: Vec<ItemInputs> = windows
                .iter()
                .zip(&frames)
                .zip(&states)
                .map(|((w, got), state)| ItemInputs {
                    frames: &got[t][..per_frame],
                    proprio: state,
                    prompt: &d.prompts[w.steps[t].task_index],
                })
                .collect();
            let inputs = processor::step_inputs(&d.model, d.pad, &items, &d.device)?;
            let mask_count = mask.iter().filter(|&&m| m > 0.0).count();
            let valid_count = valid.iter().filter(|&&v| v > 0.0).count();
            let dev = &d.device;
            let grounding = match d.grounding {
                Some(_) => {
                    let tokens = labels.len() / (b * grounding::CHANNELS);
                    let is_valid: Vec<bool> = valid.iter().map(|&v| v > 0.0).collect();
                    Some(GroundingTargets {
                        labels: Tensor::from_vec(labels, (b, tokens, grounding::CHANNELS), dev)?,
                        mask: grounding::channel_mask(&named, &is_valid, dev)?,
                    })
                }
                None => None,
            };
            steps.push(StepBatch {
                grounding,
                inputs,
                target: Tensor::from_vec(target, (b, lc, dim), dev)?,
                mask: Tensor::from_vec(mask, (b, lc), dev)?,
                valid: Tensor::from_vec(valid, b, dev)?,
                mask_count,
                valid_count,
            });
        }
        Ok(WindowBatch { steps })
    }
}

/// The dataset must fit the model: camera count, proprio and action widths. Images of
/// any size are resized to the model's (see [`decode_episode`]).
fn check_dataset(ds: &Dataset, model: &VlaConfig) -> Result<()> {
    let ctx = format!("dataset {} vs model {}", ds.root.display(), model.name);
    let mut problems = Vec::new();
    if ds.num_cameras() != model.cameras.len() {
        problems.push(format!(
            "the feature map names {} cameras ({}), the model takes {} ({})",
            ds.num_cameras(),
            ds.feature_map.cameras.join(", "),
            model.cameras.len(),
            model.cameras.join(", ")
        ));
    }
    if ds.state_dim != model.proprio_dim {
        problems.push(format!(
            "state {} has {} dimensions, the model's proprio_dim is {}",
            ds.feature_map.state, ds.state_dim, model.proprio_dim
        ));
    }
    if ds.action_dim != model.action_dim {
        problems.push(format!(
            "action {} has {} dimensions, the model's action_dim is {}",
            ds.feature_map.action, ds.action_dim, model.action_dim
        ));
    }
    if ds
        .episodes
        .iter()
        .any(|e| e.cameras.len() != ds.num_cameras())
    {
        problems.push("the dataset was opened without images".to_string());
    }
    if problems.is_empty() {
        Ok(())
    } else {
        Err(TrainError::mismatch(ctx, problems.join("; ")))
    }
}

/// A square crop: top-left corner and side, in pixels of the model-size image.
#[derive(Debug, Clone, Copy)]
struct CropBox {
    top: usize,
    left: usize,
    side: usize,
}

impl CropBox {
    /// OpenVLA-OFT's `random_resized_crop` with `scale = [area, area]`, `ratio = [1, 1]`:
    /// a square of `area` of the `size` x `size` image, anywhere in it.
    fn random(rng: &mut ChaCha8Rng, size: usize, area: f64) -> CropBox {
        let side = avavla_data::rgb::crop_side(size, area);
        let slack = size - side;
        CropBox {
            top: rng.random_range(0..=slack),
            left: rng.random_range(0..=slack),
            side,
        }
    }
}

impl PreparedData {
    /// A frame (every camera's CHW bytes) with each camera cropped by its box and resized
    /// back to the model's size.
    fn crop(&self, frame: &[u8], boxes: &[CropBox], at: (usize, usize)) -> Result<Vec<u8>> {
        let s = self.model.image_size;
        let hw = s * s;
        let mut out = Vec::with_capacity(frame.len());
        for (chw, b) in frame.chunks(3 * hw).zip(boxes) {
            let img = RgbImage::from_chw(s, s, chw).ok_or_else(|| {
                TrainError::mismatch(
                    format!("frame of episode position {} (window {})", at.0, at.1),
                    format!("{} bytes is not a {s}x{s} RGB image", chw.len()),
                )
            })?;
            let cropped = img
                .cropped(b.top, b.left, b.side)
                .and_then(|c| c.resized(s))
                .ok_or_else(|| {
                    TrainError::mismatch(
                        format!("random crop of episode position {} (window {})", at.0, at.1),
                        format!("{b:?} does not fit a {s}x{s} image"),
                    )
                })?;
            cropped.push_chw(&mut out);
        }
        Ok(out)
    }
}
