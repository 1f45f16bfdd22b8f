//! A policy's pre- and post-processing, beside the model as LeRobot keeps a policy's
//! processors, and the one place of each step for `train`, `eval`, `serve` and `bench`:
//! - its settings: [`crate::config::ProcessorConfig`], saved as `[processor]` in a model's
//!   `config.toml` beside its shapes.
//! - [`model_frame`]: one camera frame of any size as the model takes it (the
//!   checkpoint's own image pipeline, or the resize to the model's size and the center
//!   crop of a model trained with random crops).
//! - [`step_inputs`]: the model's input tensors of one policy step from per-item frames
//!   (CHW bytes at the model's image size), normalised proprio and prompt token ids: the
//!   pixel scaling to [0, 1] and the prompts' left padding. The trainer's batches
//!   (`avavla_train::batch`) and the policy step ([`crate::VlaModel::inputs`]) both build
//!   their inputs here.
//! - [`PolicyProcessor`]: the q01/q99 normalisation of the state going in and the
//!   un-normalisation of the action chunks coming out, with the statistics the checkpoint
//!   was trained with, checked against the model's widths.
//!
//! Training's frames are resized to the model's size when decoded (to cache them small),
//! by the same resize [`model_frame`] uses ([`avavla_data::RgbImage::resized`]). Prompts
//! are tokenised by
//! [`crate::PromptTokenizer::encode_instruction`], which appends the configured suffix.

use std::borrow::Cow;

use avavla_data::{RgbImage, UnnormStatistics};
use candle_core::{Device, Tensor};

use crate::config::VlaConfig;
use crate::error::{ModelError, Result};
use crate::hf::preprocess::ImagePipeline;
use crate::vla::StepInputs;

/// One camera image of any size as the model takes it, `image_size` square: through the
/// checkpoint's own pipeline when it has one (OpenVLA-OFT's, [`crate::hf::preprocess`]);
/// else resized to `image_size` ([`RgbImage::resized`], as training's frames are when
/// decoded) and center-cropped when the config says so (as training's random crops are
/// taken after that resize).
pub fn model_frame<'a>(
    cfg: &VlaConfig,
    pipeline: Option<&ImagePipeline>,
    img: &'a RgbImage,
) -> Result<Cow<'a, RgbImage>> {
    let s = cfg.image_size;
    let failed = |what: &str| {
        ModelError::Observation(format!(
            "{what} of a {}x{} image failed",
            img.height, img.width
        ))
    };
    if let Some(p) = pipeline {
        return Ok(Cow::Owned(RgbImage {
            height: s,
            width: s,
            data: p
                .apply(&img.data, img.width, img.height)
                .map_err(ModelError::Observation)?,
        }));
    }
    let sized = if (img.width, img.height) == (s, s) {
        Cow::Borrowed(img)
    } else {
        Cow::Owned(img.clone().resized(s).ok_or_else(|| failed("resize"))?)
    };
    Ok(match cfg.processor.center_crop_area {
        Some(area) => Cow::Owned(
            sized
                .into_owned()
                .center_cropped(area)
                .ok_or_else(|| failed("center crop"))?,
        ),
        None => sized,
    })
}

/// One item of a policy step before batching.
#[derive(Debug, Clone, Copy)]
pub struct ItemInputs<'a> {
    /// Every camera's frame in the config's camera order, each CHW `u8` at the model's
    /// image size, concatenated.
    pub frames: &'a [u8],
    /// The proprio state, normalised ([`PolicyProcessor::state`]).
    pub proprio: &'a [f32],
    /// The instruction's token ids ([`crate::PromptTokenizer::encode_instruction`]).
    pub prompt: &'a [u32],
}

/// The model's inputs of one policy step: pixels scaled to [0, 1], prompts left-padded
/// with `pad` to the longest. Errors name the item whose frames or proprio have the wrong
/// length for `cfg`.
pub fn step_inputs(
    cfg: &VlaConfig,
    pad: u32,
    items: &[ItemInputs],
    dev: &Device,
) -> Result<StepInputs> {
    let (b, s, cams) = (items.len(), cfg.image_size, cfg.cameras.len());
    let per_item = cams * 3 * s * s;
    let mut pixels = Vec::with_capacity(b * per_item);
    let mut proprio = Vec::with_capacity(b * cfg.proprio_dim);
    for (i, item) in items.iter().enumerate() {
        let sizes = [
            ("frame bytes", item.frames.len(), per_item),
            ("proprio values", item.proprio.len(), cfg.proprio_dim),
        ];
        if let Some((what, found, want)) = sizes.into_iter().find(|(_, f, w)| f != w) {
            return Err(ModelError::Observation(format!(
                "batch item {i}: expected {want} {what}, found {found}"
            )));
        }
        pixels.extend(item.frames.iter().map(|&p| p as f32 / 255.0));
        proprio.extend_from_slice(item.proprio);
    }
    let ls = items.iter().map(|it| it.prompt.len()).max().unwrap_or(0);
    let mut ids = Vec::with_capacity(b * ls);
    for it in items {
        ids.extend(std::iter::repeat_n(pad, ls - it.prompt.len()));
        ids.extend_from_slice(it.prompt);
    }
    Ok(StepInputs {
        pixels: Tensor::from_vec(pixels, (b, cams, 3, s, s), dev)?,
        proprio: Tensor::from_vec(proprio, (b, cfg.proprio_dim), dev)?,
        prompt_ids: Tensor::from_vec(ids, (b, ls), dev)?,
        prompt_lens: items.iter().map(|it| it.prompt.len()).collect(),
    })
}

/// See the module docs. Without statistics, the state passes as it is and actions stay in
/// the model's normalised space.
#[derive(Debug, Clone)]
pub struct PolicyProcessor {
    stats: Option<UnnormStatistics>,
}

impl PolicyProcessor {
    /// The processor of a model with config `cfg`: the statistics must have its proprio
    /// and action widths.
    pub fn new(cfg: &VlaConfig, stats: Option<UnnormStatistics>) -> Result<Self> {
        if let Some(s) = &stats {
            for (what, theirs, ours) in [
                ("proprio", s.proprio.dim(), cfg.proprio_dim),
                ("action", s.action.dim(), cfg.action_dim),
            ] {
                if theirs != ours {
                    return Err(ModelError::Config {
                        origin: "dataset statistics".into(),
                        message: format!(
                            "the statistics have {theirs} {what} dimensions, the model {ours}"
                        ),
                    });
                }
            }
        }
        Ok(Self { stats })
    }

    pub fn statistics(&self) -> Option<&UnnormStatistics> {
        self.stats.as_ref()
    }

    /// Normalises a raw proprio state in place.
    pub fn state(&self, state: &mut [f32]) -> Result<()> {
        match &self.stats {
            Some(s) => s.proprio.normalize(state).map_err(data_error),
            None => Ok(()),
        }
    }

    /// Turns a chunk of the model's normalised actions into robot actions, in place.
    pub fn actions(&self, chunk: &mut [Vec<f32>]) -> Result<()> {
        if let Some(s) = &self.stats {
            for a in chunk.iter_mut() {
                s.action.unnormalize(a).map_err(data_error)?;
            }
        }
        Ok(())
    }

    /// Brings robot actions (one, or several flat, row by row) into the model's normalised
    /// space, in place: training targets, and an expert's action compared with the model's.
    pub fn normalize_actions(&self, action: &mut [f32]) -> Result<()> {
        match &self.stats {
            Some(s) => s.action.normalize(action).map_err(data_error),
            None => Ok(()),
        }
    }
}

fn data_error(e: avavla_data::DataError) -> ModelError {
    ModelError::Observation(e.to_string())
}
