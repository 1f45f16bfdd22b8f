//! The recurrent policy step: the single entry point that evaluation and serving use.
//!
//! [`VlaModel`] is a loaded checkpoint (weights, config, tokenizer), shareable between
//! threads. The recurrent state of an episode lives in an [`EpisodeState`] owned by the
//! caller, so a server can step many episodes together with [`VlaModel::step_batch`],
//! each with its own state. [`Policy`] bundles one model handle with one episode's state
//! for the common single-episode case: `step` returns the action chunk (L_c x D, in the
//! normalised action space) and omega per camera as a patch grid; `reset` starts a new
//! episode (r^{-1} = 0).

use std::path::Path;
use std::sync::Arc;

use candle_core::{DType, Device, Tensor};

use crate::checkpoint;
use crate::config::VlaConfig;
use crate::error::{ModelError, Result};
use crate::hf::{self, preprocess::ImagePipeline, HfCheckpoint, HfOptions};
use crate::ops;
use crate::processor::{self, ItemInputs};
use crate::tokenizer::PromptTokenizer;
use crate::vla::{ForwardOptions, Pruning, StepInputs, Vla};
use avavla_data::RgbImage;

/// What the policy sees at one control step.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// One image per configured camera, in the config's camera order.
    pub images: Vec<RgbImage>,
    /// Proprioception, already normalised with the dataset statistics.
    pub proprio: Vec<f32>,
    pub instruction: String,
}

/// One value per visual token of one camera (omega, or where the LLM attends), over its
/// patch grid, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct PatchGrid {
    pub camera: String,
    pub rows: usize,
    pub cols: usize,
    pub values: Vec<f32>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct StepOutput {
    /// L_c x D actions in the normalised space.
    pub actions: Vec<Vec<f32>>,
    /// omega^t per camera, `None` when the model runs without AVA.
    pub omega: Option<Vec<PatchGrid>>,
    /// Where the LLM's action read-out rows attend among the visual tokens, per camera
    /// (`vla::StepForward::visual_attention`), when [`StepOptions::visual_attention`] asks.
    pub visual_attention: Option<Vec<PatchGrid>>,
    /// LLM sequence length of this step (shorter with pruning).
    pub seq_len: usize,
}

/// The recurrent state of one episode; empty means r^{-1} = 0 (episode start).
#[derive(Debug, Clone, Default)]
pub struct EpisodeState {
    r: Option<Tensor>,
}

impl EpisodeState {
    pub fn reset(&mut self) {
        self.r = None;
    }

    /// r^t, (L_A, d): what the next step takes as r^{t-1}; `None` at an episode start.
    pub fn recurrent_state(&self) -> Option<&Tensor> {
        self.r.as_ref()
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepOptions {
    /// Token pruning by omega.
    pub pruning: Pruning,
    /// Return [`StepOutput::visual_attention`] (needs every visual token: no pruning).
    pub visual_attention: bool,
}

impl Default for StepOptions {
    fn default() -> Self {
        Self {
            pruning: Pruning::NONE,
            visual_attention: false,
        }
    }
}

/// A loaded model: weights, config and tokenizer.
#[derive(Debug, Clone)]
pub struct VlaModel {
    cfg: VlaConfig,
    vla: Vla,
    tokenizer: PromptTokenizer,
    device: Device,
    /// The checkpoint's own frame pre-processing (OpenVLA-OFT's); without one, frames must
    /// come at the model's image size.
    image_pipeline: Option<ImagePipeline>,
}

impl VlaModel {
    pub fn new(cfg: VlaConfig, vla: Vla, tokenizer: PromptTokenizer, device: Device) -> Self {
        Self {
            cfg,
            vla,
            tokenizer,
            device,
            image_pipeline: None,
        }
    }

    /// A randomly initialised model for inference (benchmarks, tests, `init`), in f32.
    pub fn random(
        cfg: &VlaConfig,
        tokenizer: PromptTokenizer,
        seed: u64,
        device: &Device,
    ) -> Result<Self> {
        Self::random_as(cfg, tokenizer, seed, device, DType::F32)
    }

    /// [`VlaModel::random`] in `dtype`: the f32 draws, rounded to it.
    pub fn random_as(
        cfg: &VlaConfig,
        tokenizer: PromptTokenizer,
        seed: u64,
        device: &Device,
        dtype: DType,
    ) -> Result<Self> {
        check_dtype(dtype)?;
        let vla = ops::with_packed_weights(|| {
            checkpoint::random_model(cfg, &tokenizer, seed, device, dtype)
        })?;
        Ok(Self::new(cfg.clone(), vla, tokenizer, device.clone()))
    }

    /// Loads avavla's checkpoint directory, or OpenVLA-OFT's with the default
    /// [`HfOptions`], in f32.
    pub fn load(dir: &Path, device: &Device) -> Result<Self> {
        Self::load_with(dir, device, &HfOptions::default())
    }

    /// [`VlaModel::load`]; `hf` applies to an OpenVLA-OFT directory.
    pub fn load_with(dir: &Path, device: &Device, hf: &HfOptions) -> Result<Self> {
        Self::load_as(dir, device, DType::F32, hf)
    }

    /// [`VlaModel::load_with`] with the parameters, and so every activation, in `dtype`
    /// (f32, bf16 or f16): tensors stored in another dtype are converted on load, those
    /// stored in it (an OpenVLA-OFT release's bf16 shards, loaded in bf16) are not.
    pub fn load_as(dir: &Path, device: &Device, dtype: DType, hf: &HfOptions) -> Result<Self> {
        check_dtype(dtype)?;
        if !hf::is_hf_checkpoint(dir) {
            let (cfg, vla, tokenizer) =
                ops::with_packed_weights(|| checkpoint::load_checkpoint(dir, device, dtype))?;
            return Ok(Self::new(cfg, vla, tokenizer, device.clone()));
        }
        let ckpt = HfCheckpoint::open(dir, hf)?;
        let (cfg, tokenizer, images) = (ckpt.cfg.clone(), ckpt.tokenizer.clone(), ckpt.images);
        tracing::info!(dir = %dir.display(), step = %ckpt.step, "OpenVLA-OFT checkpoint");
        let vla = ops::with_packed_weights(|| ckpt.model(device, dtype))?;
        Ok(Self {
            image_pipeline: Some(images),
            ..Self::new(cfg, vla, tokenizer, device.clone())
        })
    }

    pub fn config(&self) -> &VlaConfig {
        &self.cfg
    }

    /// Whether frames are pre-processed the checkpoint's own way (OpenVLA-OFT's:
    /// [`crate::hf::preprocess`]) rather than resized to `image_size`
    /// ([`crate::processor::model_frame`]).
    pub fn preprocesses_images(&self) -> bool {
        self.image_pipeline.is_some()
    }

    pub fn tokenizer(&self) -> &PromptTokenizer {
        &self.tokenizer
    }

    pub fn vla(&self) -> &Vla {
        &self.vla
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The floating-point type of the parameters and activations ([`Vla::dtype`]).
    pub fn dtype(&self) -> DType {
        self.vla.dtype()
    }

    /// Checks an observation against the config; the error names the camera / field.
    pub fn validate(&self, obs: &Observation) -> Result<()> {
        let cfg = &self.cfg;
        let bad = |m: String| Err(ModelError::Observation(m));
        if obs.images.len() != cfg.cameras.len() {
            return bad(format!(
                "expected {} camera images ({}), found {}",
                cfg.cameras.len(),
                cfg.cameras.join(", "),
                obs.images.len()
            ));
        }
        for (img, name) in obs.images.iter().zip(&cfg.cameras) {
            if img.width == 0 || img.height == 0 {
                return bad(format!("camera {name:?}: the image is empty"));
            }
            let want = img.width * img.height * 3;
            if img.data.len() != want {
                return bad(format!(
                    "camera {name:?}: {}x{}x3 image needs {want} bytes, found {}",
                    img.height,
                    img.width,
                    img.data.len()
                ));
            }
        }
        if obs.proprio.len() != cfg.proprio_dim {
            return bad(format!(
                "proprio: expected {} values, found {}",
                cfg.proprio_dim,
                obs.proprio.len()
            ));
        }
        if let Some(i) = obs.proprio.iter().position(|v| !v.is_finite()) {
            return bad(format!("proprio[{i}] is not finite ({})", obs.proprio[i]));
        }
        if obs.instruction.trim().is_empty() {
            return bad("instruction is empty".to_string());
        }
        Ok(())
    }

    /// Validates and converts observations into the batch tensors of one step: each
    /// camera image through the checkpoint's own pre-processing or the model's center
    /// crop, then [`processor::step_inputs`] (the one builder of model inputs, which
    /// training uses too).
    pub fn inputs(&self, obs: &[Observation]) -> Result<StepInputs> {
        let mut frames = Vec::with_capacity(obs.len());
        let mut prompts = Vec::with_capacity(obs.len());
        for o in obs {
            self.validate(o)?;
            let mut chw = Vec::new();
            for img in &o.images {
                processor::model_frame(&self.cfg, self.image_pipeline.as_ref(), img)?
                    .push_chw(&mut chw);
            }
            frames.push(chw);
            prompts.push(self.tokenizer.encode_instruction(&o.instruction)?);
        }
        let items: Vec<ItemInputs> = obs
            .iter()
            .zip(&frames)
            .zip(&prompts)
            .map(|((o, chw), prompt)| ItemInputs {
                frames: chw,
                proprio: &o.proprio,
                prompt,
            })
            .collect();
        processor::step_inputs(&self.cfg, self.tokenizer.pad, &items, &self.device)
    }

    /// Steps `obs.len()` episodes together, each with its own state (updated in place).
    pub fn step_batch(
        &self,
        obs: &[Observation],
        states: &mut [EpisodeState],
        opts: &StepOptions,
    ) -> Result<Vec<StepOutput>> {
        ops::on_kernel_pool(|| self.step_batch_on_pool(obs, states, opts))
    }

    /// [`Self::step_batch`] on the calling thread (a worker of the kernels' pool).
    fn step_batch_on_pool(
        &self,
        obs: &[Observation],
        states: &mut [EpisodeState],
        opts: &StepOptions,
    ) -> Result<Vec<StepOutput>> {
        if obs.len() != states.len() {
            return Err(ModelError::Observation(format!(
                "{} observations but {} episode states",
                obs.len(),
                states.len()
            )));
        }
        if obs.is_empty() {
            return Ok(Vec::new());
        }
        if opts.visual_attention && opts.pruning.is_on() {
            return Err(ModelError::Unsupported(
                "the LLM's attention over the visual tokens is read without pruning".into(),
            ));
        }
        let inputs = self.inputs(obs)?;
        let (l_a, d) = (self.cfg.action_tokens(), self.cfg.llm.hidden);
        let zero = Tensor::zeros((l_a, d), self.dtype(), &self.device)?;
        let r_prev = states
            .iter()
            .map(|s| s.r.clone().unwrap_or_else(|| zero.clone()))
            .collect::<Vec<_>>();
        let r_prev = Tensor::stack(&r_prev, 0)?;
        let fwd = self.vla.forward(
            &inputs,
            &r_prev,
            &ForwardOptions {
                tau: self.cfg.ava.tau,
                pruning: opts.pruning,
                visual_hidden: false,
                visual_attention: opts.visual_attention,
                omega_off: false,
            },
        )?;
        let actions = fwd.actions.to_dtype(DType::F32)?.to_vec3::<f32>()?;
        let rows = |t: &Option<Tensor>| {
            t.as_ref()
                .map(|o| o.to_dtype(DType::F32)?.to_vec2::<f32>())
                .transpose()
        };
        let (omega, attention) = (rows(&fwd.omega)?, rows(&fwd.visual_attention)?);
        if let Some(r) = &fwd.r {
            for (i, s) in states.iter_mut().enumerate() {
                s.r = Some(r.get(i)?);
            }
        }
        let grid = self.cfg.grid();
        let per_camera = |values: &[f32]| -> Vec<PatchGrid> {
            self.cfg
                .cameras
                .iter()
                .zip(values.chunks(grid * grid))
                .map(|(camera, values)| PatchGrid {
                    camera: camera.clone(),
                    rows: grid,
                    cols: grid,
                    values: values.to_vec(),
                })
                .collect()
        };
        Ok(actions
            .into_iter()
            .enumerate()
            .map(|(i, actions)| StepOutput {
                actions,
                omega: omega.as_ref().map(|o| per_camera(&o[i])),
                visual_attention: attention.as_ref().map(|a| per_camera(&a[i])),
                seq_len: fwd.seq_len,
            })
            .collect())
    }
}

/// The floating-point types a model runs in.
pub const DTYPES: [DType; 3] = [DType::F32, DType::BF16, DType::F16];

fn check_dtype(dtype: DType) -> Result<()> {
    if DTYPES.contains(&dtype) {
        return Ok(());
    }
    Err(ModelError::Unsupported(format!(
        "a model runs in f32, bf16 or f16, not {dtype:?}"
    )))
}

/// One episode: a model handle plus that episode's recurrent state.
#[derive(Debug, Clone)]
pub struct Policy {
    model: Arc<VlaModel>,
    state: EpisodeState,
    pub options: StepOptions,
}

impl Policy {
    pub fn new(model: Arc<VlaModel>) -> Self {
        Self {
            model,
            state: EpisodeState::default(),
            options: StepOptions::default(),
        }
    }

    pub fn model(&self) -> &Arc<VlaModel> {
        &self.model
    }

    /// Predicts the action chunk for `obs` and advances the recurrent state.
    pub fn step(&mut self, obs: &Observation) -> Result<StepOutput> {
        let mut out = self.model.step_batch(
            std::slice::from_ref(obs),
            std::slice::from_mut(&mut self.state),
            &self.options,
        )?;
        Ok(out.remove(0))
    }

    /// Starts a new episode: r^{-1} = 0.
    pub fn reset(&mut self) {
        self.state.reset();
    }
}
