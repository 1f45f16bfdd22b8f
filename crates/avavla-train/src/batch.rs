//! Training windows -> tensors.
//!
//! [`PreparedData`] is built once per run: it checks the dataset against the model
//! (cameras, image size, state and action widths), decodes every PNG once into a u8 CHW
//! frame cache (decoding per step would cost more than the tiny models' steps), tokenises
//! each task's prompt once, and keeps the q01/q99 statistics. A [`Batcher`] over it cuts
//! the windows with the data crate's `WindowSampler` (`T` policy steps `L_c` frames apart,
//! chunk targets padded and masked at the episode end) and turns a batch of windows into
//! one [`StepBatch`] per policy step: pixels in [0, 1], normalised proprio, left-padded
//! prompt ids, normalised chunk targets and their masks.
//!
//! Which windows a micro-batch holds is a pure function of (seed, micro-batch index): the
//! stream of windows is epoch after epoch, each epoch shuffled by `(seed, epoch)`
//! (`WindowSampler::epoch_order`), and micro-batch `i` is positions `[i B, (i + 1) B)` of
//! that stream. A resumed run therefore needs no sampler state beyond the step count.

use std::collections::HashMap;

use avavla_data::{Dataset, UnnormStatistics, WindowConfig, WindowRef, WindowSampler};
use avavla_model::vla::StepInputs;
use avavla_model::{PromptTokenizer, VlaConfig};
use candle_core::{Device, Tensor};

use crate::config::DataConfig;
use crate::error::{Result, TrainError};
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
    /// The dataset without its PNG bytes (windows are cut from this one).
    meta: Dataset,
    /// Per episode: frames x cameras x 3 x S x S bytes.
    frames: Vec<Vec<u8>>,
    /// Prompt token ids per task index.
    prompts: Vec<Vec<u32>>,
    stats: UnnormStatistics,
    /// The grounding loss's labeller and the colours each task's instruction names.
    grounding: Option<(PatchLabeller, Vec<Vec<usize>>)>,
    pad: u32,
    cameras: usize,
    image_size: usize,
    patch: usize,
    chunk: usize,
    action_dim: usize,
    device: Device,
}

impl PreparedData {
    pub fn new(
        dataset: &Dataset,
        model: &VlaConfig,
        tokenizer: &PromptTokenizer,
        stats: UnnormStatistics,
        grounding: Option<&GroundingConfig>,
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
        let frames = decode_all(dataset, model.image_size)?;
        let episodes = dataset
            .episodes
            .iter()
            .map(|e| {
                let mut e = e.clone();
                e.cameras = Vec::new();
                e
            })
            .collect();
        let meta = Dataset {
            root: dataset.root.clone(),
            info: dataset.info.clone(),
            feature_map: dataset.feature_map.clone(),
            tasks: dataset.tasks.clone(),
            episodes,
            state_dim: dataset.state_dim,
            action_dim: dataset.action_dim,
            image_shapes: dataset.image_shapes.clone(),
        };
        Ok(PreparedData {
            meta,
            frames,
            prompts,
            stats,
            grounding,
            pad: tokenizer.pad,
            cameras: model.cameras.len(),
            image_size: model.image_size,
            patch: model.patch_size,
            chunk: model.chunk_len,
            action_dim: model.action_dim,
            device: device.clone(),
        })
    }

    /// A batcher cutting windows of `steps` policy steps where `data` lets them start.
    pub fn batcher(&self, steps: usize, data: &DataConfig, seed: u64) -> Result<Batcher<'_>> {
        let sampler = WindowSampler::new(
            &self.meta,
            WindowConfig {
                steps,
                chunk: self.chunk,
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
                    self.chunk,
                    (steps - 1) * self.chunk + 1
                ),
            ));
        }
        Ok(Batcher {
            data: self,
            sampler,
            epoch: None,
        })
    }
}

/// Cuts and converts training windows; see the module docs for the sampling order.
pub struct Batcher<'a> {
    data: &'a PreparedData,
    sampler: WindowSampler<'a>,
    /// The most recent epoch's shuffled order.
    epoch: Option<(u64, Vec<WindowRef>)>,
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

    /// The tensors of a batch of windows.
    pub fn load(&self, refs: &[WindowRef]) -> Result<WindowBatch> {
        let d = self.data;
        let windows = self.sampler.load_batch(refs)?;
        let b = windows.len();
        let t_steps = self.sampler.config().steps;
        let (s, cams, lc, dim) = (d.image_size, d.cameras, d.chunk, d.action_dim);
        let per_frame = cams * 3 * s * s;
        let mut steps = Vec::with_capacity(t_steps);
        for t in 0..t_steps {
            let mut pixels = Vec::with_capacity(b * per_frame);
            let mut proprio = Vec::new();
            let mut target = Vec::with_capacity(b * lc * dim);
            let mut mask = Vec::with_capacity(b * lc);
            let mut valid = Vec::with_capacity(b);
            let mut prompts = Vec::with_capacity(b);
            let mut labels = Vec::new();
            let mut named = Vec::with_capacity(b);
            for (w, r) in windows.iter().zip(refs) {
                let step = &w.steps[t];
                let frame = &d.frames[r.episode][step.frame * per_frame..][..per_frame];
                pixels.extend(frame.iter().map(|&p| p as f32 / 255.0));
                if let Some((labeller, per_task)) = &d.grounding {
                    let n = &per_task[step.task_index];
                    labels.extend(labeller.labels(frame, s, d.patch, n));
                    named.push(n.clone());
                }
                let mut state = step.state.clone();
                d.stats.proprio.normalize(&mut state)?;
                proprio.extend(state);
                let mut actions = step.actions.clone();
                d.stats.action.normalize(&mut actions)?;
                target.extend(actions);
                mask.extend(step.mask.iter().map(|&m| if m { 1f32 } else { 0.0 }));
                valid.push(if step.valid { 1f32 } else { 0.0 });
                prompts.push(&d.prompts[step.task_index]);
            }
            let ls = prompts.iter().map(|p| p.len()).max().unwrap_or(0);
            let mut ids = Vec::with_capacity(b * ls);
            for p in &prompts {
                ids.extend(std::iter::repeat_n(d.pad, ls - p.len()));
                ids.extend_from_slice(p);
            }
            let mask_count = mask.iter().filter(|&&m| m > 0.0).count();
            let valid_count = valid.iter().filter(|&&v| v > 0.0).count();
            let dev = &d.device;
            let proprio_dim = proprio.len() / b;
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
                inputs: StepInputs {
                    pixels: Tensor::from_vec(pixels, (b, cams, 3, s, s), dev)?,
                    proprio: Tensor::from_vec(proprio, (b, proprio_dim), dev)?,
                    prompt_ids: Tensor::from_vec(ids, (b, ls), dev)?,
                    prompt_lens: prompts.iter().map(|p| p.len()).collect(),
                },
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

/// Decodes every frame of every camera into per-episode CHW u8 buffers of `size` x `size`
/// (resized when the dataset's images have another size), episodes spread over the
/// available cores.
fn decode_all(ds: &Dataset, size: usize) -> Result<Vec<Vec<u8>>> {
    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(ds.episodes.len().max(1));
    let mut out: HashMap<usize, Vec<u8>> = HashMap::new();
    std::thread::scope(|scope| -> Result<()> {
        let handles: Vec<_> = (0..threads)
            .map(|k| {
                scope.spawn(move || -> Result<Vec<(usize, Vec<u8>)>> {
                    (k..ds.episodes.len())
                        .step_by(threads)
                        .map(|e| Ok((e, decode_episode(ds, e, size)?)))
                        .collect()
                })
            })
            .collect();
        for h in handles {
            out.extend(h.join().expect("decoder thread panicked")?);
        }
        Ok(())
    })?;
    Ok((0..ds.episodes.len())
        .map(|e| out.remove(&e).expect("every episode decoded"))
        .collect())
}

/// Episode `e`'s frames as CHW bytes of `size` x `size` (resized when the dataset's
/// images have another size).
fn decode_episode(ds: &Dataset, e: usize, size: usize) -> Result<Vec<u8>> {
    let ep = &ds.episodes[e];
    let mut buf = Vec::new();
    let all: Vec<usize> = (0..ep.frames).collect();
    for (f, images) in ep.images_of(&all)?.into_iter().enumerate() {
        for img in images {
            let (h, w, n) = (img.height, img.width, img.data.len());
            let img = img.resized(size).ok_or_else(|| {
                TrainError::mismatch(
                    format!("dataset {} episode {}", ds.root.display(), ep.index),
                    format!("frame {f}: {h}x{w} image of {n} bytes"),
                )
            })?;
            let hw = size * size;
            for c in 0..3 {
                buf.extend(img.data[c..].iter().step_by(3).take(hw));
            }
        }
    }
    Ok(buf)
}
