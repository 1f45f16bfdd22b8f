//! Checkpoint directories as OpenVLA-OFT's fine-tuning script (`vla-scripts/finetune.py`)
//! writes them, loaded as they are:
//!
//! - `config.json` (prismatic's `OpenVLAConfig`) and `preprocessor_config.json` -> a
//!   [`VlaConfig`] ([`config`]);
//! - the merged model, `model.safetensors` or `model-0000k-of-0000n.safetensors` with
//!   `model.safetensors.index.json`, usually bf16 (converted on load to the dtype the model
//!   runs in, f32 unless asked, kept in bf16), and the separate
//!   `action_head--{step}_checkpoint.pt` / `proprio_projector--{step}_checkpoint.pt`
//!   ([`weights`], read by [`pickle`] without running pickle code), the newest step unless
//!   [`HfOptions::step`] says otherwise;
//! - the Llama `tokenizer.json` as shipped, with the prompt conventions of OFT's
//!   `predict_action` (the `"▁"` piece after `Out:`);
//! - the inference image pre-processing ([`preprocess`]).
//!
//! [`export`] writes this layout from any checkpoint avavla loads.
//!
//! `dataset_statistics.json` sits next to these in OpenVLA's own layout and is read by the
//! callers that (un)normalise, exactly as for avavla's checkpoints.

pub mod config;
pub mod export;
pub mod generator;
pub mod pickle;
pub mod preprocess;
pub mod weights;

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;

use crate::checkpoint::{self, special_tokens};
use crate::config::VlaConfig;
use crate::error::{ModelError, Result};
use crate::tokenizer::PromptTokenizer;
use crate::vla::Vla;
use config::{OpenVlaConfig, PreprocessorConfig};
use preprocess::ImagePipeline;
use weights::Weights;

pub const CONFIG_JSON: &str = "config.json";
pub const PREPROCESSOR_JSON: &str = "preprocessor_config.json";

/// Whether `dir` is an HF-layout (OpenVLA-OFT) checkpoint rather than avavla's own.
pub fn is_hf_checkpoint(dir: &Path) -> bool {
    dir.join(CONFIG_JSON).is_file() && !dir.join(checkpoint::CONFIG_FILE).exists()
}

/// What an OFT checkpoint does not record: the run's inference settings. The defaults are
/// those of OFT's LIBERO evaluation (`run_libero_eval.py`: two images, third-person then
/// wrist; `center_crop = True`; `NUM_ACTIONS_CHUNK = 8`).
#[derive(Debug, Clone, PartialEq)]
pub struct HfOptions {
    /// Training step of the `.pt` components; `None` = the newest saved.
    pub step: Option<u64>,
    /// Camera names, in the order of the model's images (`num_images_in_input` of them).
    pub cameras: Vec<String>,
    pub chunk_len: usize,
    pub center_crop: bool,
    /// For an AVA-VLA checkpoint: what its evaluation sets.
    pub ava: AvaOptions,
}

impl Default for HfOptions {
    fn default() -> Self {
        Self {
            step: None,
            cameras: vec!["image".to_string(), "wrist_image".to_string()],
            chunk_len: 8,
            center_crop: true,
            ava: AvaOptions::default(),
        }
    }
}

/// The sink patches of the AVA-VLA release's LIBERO evaluation (2 images of 16 x 16).
pub const LIBERO_SINK_TOKENS: [usize; 8] = [68, 75, 180, 187, 324, 331, 436, 443];

/// What the AVA-VLA release passes its `AttentionWeightGenerator` on the command line
/// instead of saving it. The defaults are its LIBERO settings.
#[derive(Debug, Clone, PartialEq)]
pub struct AvaOptions {
    /// `score_config` = (s_pos, s_neg, bias): omega = bias + rho_0 s_pos + rho_1 s_neg
    /// (LIBERO (1.9, 0.1, 0.0); CALVIN (1.0, -1.0, 1.0)).
    pub score: (f64, f64, f64),
    /// `sink_ids`: visual tokens clamped to omega >= 1; `None` = [`LIBERO_SINK_TOKENS`].
    pub sink_tokens: Option<Vec<usize>>,
}

impl Default for AvaOptions {
    fn default() -> Self {
        Self {
            score: (1.9, 0.1, 0.0),
            sink_tokens: None,
        }
    }
}

/// An opened OFT checkpoint: its config, tokenizer, image pipeline and tensors.
pub struct HfCheckpoint {
    pub cfg: VlaConfig,
    pub tokenizer: PromptTokenizer,
    pub images: ImagePipeline,
    /// The training step whose `.pt` components were read.
    pub step: weights::Step,
    weights: Weights,
}

impl HfCheckpoint {
    /// Reads the configs and tokenizer, opens the weights and checks every tensor against
    /// the derived config (one error naming each missing, unexpected or misshapen tensor and
    /// its file).
    pub fn open(dir: &Path, opts: &HfOptions) -> Result<Self> {
        let hf: OpenVlaConfig = config::read_json(dir, CONFIG_JSON)?;
        weights::check_supported(dir)?;
        let step = weights::choose_step(dir, opts.step)?;
        let weights = Weights::open(dir, step)?;
        let cfg = config::derive(dir, &hf, &weights, opts)?;
        let pre: PreprocessorConfig = config::read_json(dir, PREPROCESSOR_JSON)?;
        config::check_preprocessor(dir, &pre, &cfg)?;
        check_tensors(dir, &cfg, &weights)?;
        let tokenizer = read_tokenizer(dir, &cfg)?;
        let images = ImagePipeline {
            center_crop: opts.center_crop,
            size: cfg.image_size,
        };
        Ok(Self {
            cfg,
            tokenizer,
            images,
            step,
            weights,
        })
    }

    /// The network for inference, its parameters in `dtype` on `dev` (converted where
    /// stored in another: a release's bf16 shards stay bf16 in bf16).
    pub fn model(self, dev: &Device, dtype: DType) -> Result<Vla> {
        let special = special_tokens(&self.tokenizer);
        let vb = VarBuilder::from_backend(Box::new(self.weights), dtype, dev.clone());
        Ok(Vla::new(vb, &self.cfg, special)?)
    }

    /// Every tensor as f32 on `dev` (a training run's starting point), including those the
    /// model never runs (the last ViT blocks, the heads, `lm_head`).
    pub fn tensors(&self, dev: &Device) -> Result<HashMap<String, Tensor>> {
        self.weights.all(DType::F32, dev)
    }
}

fn read_tokenizer(dir: &Path, cfg: &VlaConfig) -> Result<PromptTokenizer> {
    let path = dir.join(checkpoint::TOKENIZER_FILE);
    if !path.is_file() {
        return Err(ModelError::Checkpoint {
            dir: dir.to_path_buf(),
            message: format!("missing {}", checkpoint::TOKENIZER_FILE),
        });
    }
    let tokenizer =
        PromptTokenizer::from_file(&path)?.with_prompt_suffix(cfg.processor.prompt_suffix_token);
    checkpoint::check_vocab(cfg, &tokenizer)?;
    Ok(tokenizer)
}

/// Every tensor the config needs is there with its shape, and nothing else is.
fn check_tensors(dir: &Path, cfg: &VlaConfig, weights: &Weights) -> Result<()> {
    let problems = checkpoint::tensor_problems(cfg, weights.shapes(), |n| weights.origin(n))?;
    if problems.is_empty() {
        return Ok(());
    }
    Err(ModelError::Checkpoint {
        dir: dir.to_path_buf(),
        message: format!(
            "the tensors do not match {CONFIG_JSON}:\n  {}",
            problems.join("\n  ")
        ),
    })
}
