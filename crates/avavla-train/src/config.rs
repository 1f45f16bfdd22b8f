//! `TrainConfig`: every setting of a training run, read from TOML.
//!
//! This module owns the config structs, their defaults (the paper's recipe where it gives
//! one: T = 4, detach after the 2nd step, lambda = 1, c = 0.6, lr 5e-4 with warm-up and
//! cosine decay, max grad norm 1, tau 1.0 -> 0.1 over the first 80 % of steps, LoRA rank
//! 32 / alpha 16), their validation, and the part of a config that a resumed run must
//! share with the run it continues. Unknown keys are rejected at every level
//! (`deny_unknown_fields`) and the error names the file and the key, so a typo is an error
//! instead of a silently ignored setting. Relative paths inside a config file are taken
//! relative to that file's folder.

use std::path::{Path, PathBuf};

use avavla_data::FeatureMap;
use avavla_model::config::parse_toml;
use avavla_model::VlaConfig;
use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainError};
use crate::grounding::GroundingConfig;

/// Where the model comes from, plus the two switches that turn AVA-VLA into the
/// OpenVLA-OFT baseline (`use_ava = false`, `state_init = false`).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSource {
    /// A built-in preset (`tiny`, `small`, ...), trained from a seeded random init.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub preset: Option<String>,
    /// A model checkpoint directory to start from (config, weights and tokenizer).
    /// Parameters it lacks that belong to the AVA module or the recurrent-state MLP B are
    /// freshly initialised, so an OpenVLA-OFT checkpoint can start an AVA-VLA run.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_checkpoint: Option<PathBuf>,
    /// Training step of an OpenVLA-OFT `init_checkpoint`'s `.pt` components
    /// (`action_head--{step}_checkpoint.pt`, ...), as `--step` is for `serve`, `eval` and
    /// `bench`; default: the newest saved.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_checkpoint_step: Option<u64>,
    /// Overrides the model config's `use_ava`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub use_ava: Option<bool>,
    /// Overrides the model config's `state_init`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub state_init: Option<bool>,
    /// Overrides the model config's `film` (OFT+'s language-conditioned ViT).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub film: Option<bool>,
    /// Overrides the model config's `image_size` (a multiple of its `patch_size`): a
    /// preset trained at another resolution. The dataset's frames are resized to it. A
    /// checkpoint's position embeddings fix its image size: starting one at another size
    /// fails, naming the mismatched tensors.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image_size: Option<usize>,
    /// Overrides the model config's `proprio_dim`: a preset trained on a robot whose state
    /// has another width. A checkpoint's projector fixes it (starting one with another
    /// width fails, naming the mismatched tensors).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub proprio_dim: Option<usize>,
    /// Overrides the model config's `action_dim` (D), as `proprio_dim`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action_dim: Option<usize>,
    /// Overrides the AVA score head's `[s_pos, s_neg, bias]` (omega = bias + rho_0 s_pos +
    /// rho_1 s_neg; the AVA-VLA release's `score_config`: LIBERO `[1.9, 0.1, 0]`, omega in
    /// [0.1, 1.9]; CALVIN `[1, -1, 1]`, omega in [0, 2]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ava_score_config: Option<[f64; 3]>,
    /// Overrides the model config's `ava.neutral_start` (omega = 1 at the steps whose
    /// r^{t-1} is the start state).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ava_neutral_start: Option<bool>,
    /// Overrides the model config's `ava.gate` (the LLM uses U = 1 + g (omega - 1), g a
    /// learned scalar starting at 0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ava_gate: Option<bool>,
    /// Overrides the model config's `ava.detach_inputs` (the AVA module's losses train the
    /// module only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ava_detach_inputs: Option<bool>,
}

impl ModelSource {
    /// Applies the overrides to a model config; an `image_size` that is not a positive
    /// multiple of the model's patch size is refused.
    pub fn apply_overrides(&self, cfg: &mut VlaConfig) -> Result<()> {
        if let Some(v) = self.use_ava {
            cfg.use_ava = v;
        }
        if let Some(v) = self.state_init {
            cfg.state_init = v;
        }
        if let Some(v) = self.film {
            cfg.film = v;
        }
        if let Some([s_pos, s_neg, bias]) = self.ava_score_config {
            (cfg.ava.s_pos, cfg.ava.s_neg, cfg.ava.bias) = (s_pos, s_neg, bias);
        }
        if let Some(v) = self.ava_neutral_start {
            cfg.ava.neutral_start = v;
        }
        if let Some(v) = self.ava_gate {
            cfg.ava.gate = v;
        }
        if let Some(v) = self.ava_detach_inputs {
            cfg.ava.detach_inputs = v;
        }
        if let Some(v) = self.image_size {
            if v == 0 || !v.is_multiple_of(cfg.patch_size) {
                return Err(TrainError::Config {
                    origin: "model.image_size".to_string(),
                    message: format!(
                        "{v} is not a positive multiple of model {}'s patch_size {}",
                        cfg.name, cfg.patch_size
                    ),
                });
            }
            cfg.image_size = v;
        }
        for (key, value, slot) in [
            ("model.proprio_dim", self.proprio_dim, &mut cfg.proprio_dim),
            ("model.action_dim", self.action_dim, &mut cfg.action_dim),
        ] {
            match value {
                Some(0) => {
                    return Err(TrainError::Config {
                        origin: key.to_string(),
                        message: "must be > 0".to_string(),
                    })
                }
                Some(v) => *slot = v,
                None => {}
            }
        }
        Ok(())
    }
}

/// Which dataset features feed the model and how windows are cut from the episodes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DataConfig {
    /// Cameras (model order), proprio state and action feature keys.
    pub features: FeatureMap,
    /// Key of the statistics in `dataset_statistics.json`; default: the dataset folder's
    /// name.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub unnorm_key: Option<String>,
    /// Per action dimension, whether it is q01/q99-normalised; default: all but the last
    /// (the gripper, already in [-1, 1]), as OpenVLA.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub action_mask: Option<Vec<bool>>,
    /// Frames between consecutive window starts.
    pub start_stride: usize,
    /// Also train on windows that run past the episode end (their missing steps are
    /// masked out of the loss).
    pub allow_partial: bool,
    /// Latest frame a window may start at (default: no limit).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_start: Option<usize>,
    /// OpenVLA-OFT's training augmentation: crop each window's camera images to a random
    /// square of `crop_area` of the image and resize it back (models trained so are run
    /// with the 90 %-area center crop: `serve` / `eval` default).
    pub random_crop: bool,
    /// Fraction of the image area the random crop keeps (OFT: 0.9).
    pub crop_area: f64,
    /// Memory for decoded frames, MB: a dataset whose frames fit is decoded up front, a
    /// larger one is streamed through a cache of this size.
    pub frame_cache_mb: usize,
    /// Threads decoding ahead of the trainer when streaming (0: one per core but one).
    pub decode_workers: usize,
    /// Micro-batches whose frames are decoded ahead when streaming.
    pub prefetch_batches: usize,
}

impl Default for DataConfig {
    fn default() -> Self {
        DataConfig {
            features: FeatureMap::default(),
            unnorm_key: None,
            action_mask: None,
            start_stride: 1,
            allow_partial: false,
            max_start: None,
            random_crop: false,
            crop_area: 0.9,
            frame_cache_mb: 4096,
            decode_workers: 0,
            prefetch_batches: 8,
        }
    }
}

/// A parameter group that LoRA can adapt.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LoraGroup {
    /// `language_model.*`: the LLM backbone.
    Llm,
    /// `vision_backbone.*`: both ViT branches.
    Vision,
}

/// Low-rank adaptation: W' = W + (alpha / rank) lora_B lora_A on the linear layers of `groups`,
/// whose other parameters stay frozen. Everything outside those groups (AVA module,
/// action head, projectors, B) is trained fully.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LoraConfig {
    pub enabled: bool,
    pub rank: usize,
    pub alpha: f64,
    pub groups: Vec<LoraGroup>,
}

impl Default for LoraConfig {
    fn default() -> Self {
        LoraConfig {
            enabled: false,
            rank: 32,
            alpha: 16.0,
            groups: vec![LoraGroup::Llm, LoraGroup::Vision],
        }
    }
}

/// How the score head's temperature goes from `tau_start` to `tau_end`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TauSchedule {
    /// Linearly over the annealing span: what the quickstart trains with (its full
    /// variant's memory success fell from 87.5 to 78.8 % with the exponential one).
    #[default]
    Linear,
    /// The AVA-VLA release's (`SoftmaxScoreHead`): tau_start * exp(-alpha * step), alpha =
    /// ln(tau_start / tau_end) / span, held at tau_end.
    Exponential,
}

/// Which optimiser updates the hidden weight matrices ([`crate::optim::muon_owns`] says
/// which parameters those are).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum OptimizerKind {
    /// AdamW for every parameter (OpenVLA-OFT's recipe for fine-tuning a pretrained VLA).
    Adamw,
    /// Muon for the hidden weight matrices, AdamW for the rest: the recipe under which the
    /// from-scratch presets learn to use their images.
    Muon,
}

/// Muon's default peak learning rate: the best of those measured with the probe (2e-3 vs
/// 5e-3 and 2e-2, PyTorch replica, docs/training.md).
pub const DEFAULT_MUON_LR: f64 = 2e-3;

impl OptimizerKind {
    pub fn name(&self) -> &'static str {
        match self {
            OptimizerKind::Adamw => "adamw",
            OptimizerKind::Muon => "muon",
        }
    }
}

/// serde's `default = "..."` takes a function per default value; this writes them.
macro_rules! default_fns {
    ($($name:ident: $ty:ty = $value:expr;)*) => {
        $(fn $name() -> $ty { $value })*
    };
}

default_fns! {
    d_one: usize = 1;
    d_lr: f64 = 5e-4;
    d_weight_decay: f64 = 0.01;
    d_warmup_frac: f64 = 0.1;
    d_warmup_start: f64 = 0.1;
    d_lr_floor: f64 = 0.1;
    d_muon_lr: f64 = DEFAULT_MUON_LR;
    d_muon_momentum: f64 = 0.95;
    d_betas: [f64; 2] = [0.9, 0.999];
    d_eps: f64 = 1e-8;
    d_max_grad_norm: f64 = 1.0;
    d_window: usize = 4;
    d_detach_after: usize = 2;
    d_lambda: f64 = 1.0;
    d_omega_target: f64 = 0.6;
    d_tau_start: f64 = 1.0;
    d_tau_end: f64 = 0.1;
    d_tau_frac: f64 = 0.8;
    d_checkpoint_every: usize = 1000;
    d_keep_last: usize = 3;
    d_log_every: usize = 10;
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub model: ModelSource,
    #[serde(default)]
    pub data: DataConfig,
    /// Optimiser steps.
    pub steps: usize,
    /// Windows per micro-batch; one optimiser step sees `batch_size * grad_accum` windows.
    pub batch_size: usize,
    /// Micro-batches whose gradients are averaged before each optimiser step.
    #[serde(default = "d_one")]
    pub grad_accum: usize,
    /// Peak learning rate.
    #[serde(default = "d_lr")]
    pub lr: f64,
    /// Decoupled (AdamW) weight decay; not applied to biases, norm weights and LayerScale
    /// (every parameter of rank <= 1).
    #[serde(default = "d_weight_decay")]
    pub weight_decay: f64,
    /// Fraction of the steps spent in the linear warm-up.
    #[serde(default = "d_warmup_frac")]
    pub warmup_frac: f64,
    /// The warm-up starts at `warmup_start * lr`.
    #[serde(default = "d_warmup_start")]
    pub warmup_start: f64,
    /// The cosine decay ends at `lr_floor * lr`.
    #[serde(default = "d_lr_floor")]
    pub lr_floor: f64,
    /// `adamw` or `muon` (Muon for the hidden weight matrices, AdamW for the rest; see
    /// `optim`). Default: `muon` when the model starts from a preset (from scratch, where
    /// AdamW alone leaves the policy ignoring its images), `adamw` when it starts from a
    /// checkpoint (the OpenVLA-OFT fine-tuning recipe).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub optimizer: Option<OptimizerKind>,
    /// Muon's peak learning rate (it follows the same warm-up and decay as `lr`).
    #[serde(default = "d_muon_lr")]
    pub muon_lr: f64,
    /// Muon's (Nesterov) momentum.
    #[serde(default = "d_muon_momentum")]
    pub muon_momentum: f64,
    #[serde(default = "d_betas")]
    pub adam_betas: [f64; 2],
    #[serde(default = "d_eps")]
    pub adam_eps: f64,
    /// Global gradient-norm clipping threshold; 0 turns clipping off.
    #[serde(default = "d_max_grad_norm")]
    pub max_grad_norm: f64,
    /// T: policy steps per training window.
    #[serde(default = "d_window")]
    pub window: usize,
    /// The recurrent state is detached every `detach_after` steps: the link from step
    /// t - 1 to step t (0-based) carries no gradient when t % detach_after == 0. With
    /// T = 4 and 2 (the paper): gradient segments [0, 1] and [2, 3]. 0: never detached.
    #[serde(default = "d_detach_after")]
    pub detach_after: usize,
    /// lambda, the weight of L_omega.
    #[serde(default = "d_lambda")]
    pub lambda_omega: f64,
    /// c, the target mean of omega.
    #[serde(default = "d_omega_target")]
    pub omega_target: f64,
    /// Score-head softmax temperature at step 0 ...
    #[serde(default = "d_tau_start")]
    pub tau_start: f64,
    /// ... annealed to this value ([`TrainConfig::tau_schedule`]) ...
    #[serde(default = "d_tau_end")]
    pub tau_end: f64,
    /// ... over this fraction of the steps, then held.
    #[serde(default = "d_tau_frac")]
    pub tau_anneal_frac: f64,
    /// `linear` (default) or `exponential` (the AVA-VLA release's).
    #[serde(default)]
    pub tau_schedule: TauSchedule,
    /// beta, the weight of L_follow, the loss that makes omega rank the visual tokens as
    /// the LLM's action read-out attends to them (`loss` module; a departure from the
    /// paper). 0 (default): off.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub omega_follow: f64,
    /// Shares of the visual tokens pruned by omega while training, taken in turn by the
    /// optimiser steps (step k uses entry k mod len), so the action loss sees what
    /// pruning does (a departure from the paper, which prunes only at inference). Empty
    /// (default): never. AVA only.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub train_prune_ratios: Vec<f64>,
    /// The share of the steps, in [0, 1], after which [`Self::train_prune_ratios`] apply
    /// (before it every step is unpruned): pruned steps only once omega's ranking has
    /// been learned and its temperature annealed. 0 (default): from the first step.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub train_prune_from: f64,
    /// A pruned step also runs its micro-batches unpruned and averages the two losses, so
    /// the unpruned action loss is trained at every step (a pruned step otherwise takes an
    /// unpruned step's place). false (default): the pruned pass alone.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub train_prune_paired: bool,
    /// The share of the steps, in [0, 1), during which the variants with AVA train with
    /// omega = 1 on every token (AVA's modulation off; the score head is still trained by
    /// L_follow and still ranks the tokens for pruned steps), as the paper continues a
    /// trained OpenVLA-OFT with AVA: the same run, first without AVA's modulation, then
    /// with it. A departure from the paper's single phase. 0 (default): AVA from the first
    /// step.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub ava_from: f64,
    #[serde(default)]
    pub lora: LoraConfig,
    /// The colour-word grounding loss (a departure from the paper, see
    /// [`crate::grounding`]); off when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grounding: Option<GroundingConfig>,
    /// A training checkpoint every this many steps (and always after the last); 0: only
    /// after the last.
    #[serde(default = "d_checkpoint_every")]
    pub checkpoint_every: usize,
    /// Training checkpoints kept (the newest); at least 1.
    #[serde(default = "d_keep_last")]
    pub keep_last: usize,
    /// Seeds the parameter init, the LoRA init and the window order.
    #[serde(default)]
    pub seed: u64,
    /// One metrics line (means over the interval) every this many steps.
    #[serde(default = "d_log_every")]
    pub log_every: usize,
}

/// Whether an optional weight is off (such keys are left out of written configs, so a
/// config that does not use them keeps its hash).
fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

/// Keys that only decide bookkeeping; a resumed run may change them.
const BOOKKEEPING_KEYS: [&str; 3] = ["checkpoint_every", "keep_last", "log_every"];

impl TrainConfig {
    /// A config for `preset` with every other setting at its default.
    pub fn for_preset(preset: &str, steps: usize, batch_size: usize) -> Self {
        let text =
            format!("steps = {steps}\nbatch_size = {batch_size}\n[model]\npreset = \"{preset}\"\n");
        Self::from_toml(&text, "built-in").expect("the built-in config is valid")
    }

    /// Parses and validates a TOML document; `origin` (a file name) names it in errors.
    pub fn from_toml(text: &str, origin: &str) -> Result<Self> {
        parse_toml(text, Self::validate).map_err(|message| TrainError::Config {
            origin: origin.to_string(),
            message,
        })
    }

    /// Reads a config file; a relative `model.init_checkpoint` is resolved against the
    /// file's folder.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| TrainError::io(path, e))?;
        let mut cfg = Self::from_toml(&text, &path.display().to_string())?;
        if let Some(p) = &cfg.model.init_checkpoint {
            if p.is_relative() {
                let base = path.parent().unwrap_or(Path::new(""));
                cfg.model.init_checkpoint = Some(base.join(p));
            }
        }
        Ok(cfg)
    }

    /// The optimiser this run uses (`optimizer`, or its default for the model source).
    pub fn optimizer_kind(&self) -> OptimizerKind {
        self.optimizer
            .unwrap_or(if self.model.init_checkpoint.is_some() {
                OptimizerKind::Adamw
            } else {
                OptimizerKind::Muon
            })
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("TrainConfig always serialises")
    }

    /// Every problem of the config, joined (none: `Ok`).
    fn validate(&self) -> std::result::Result<(), String> {
        let mut problems = Vec::new();
        match (&self.model.preset, &self.model.init_checkpoint) {
            (Some(_), Some(_)) => {
                problems.push("model: give either preset or init_checkpoint, not both".to_string())
            }
            (None, None) => {
                problems.push("model: one of preset or init_checkpoint is needed".to_string())
            }
            _ => {}
        }
        if self.model.init_checkpoint_step.is_some() && self.model.init_checkpoint.is_none() {
            problems.push("model: init_checkpoint_step needs an init_checkpoint".to_string());
        }
        self.schedule_problems(&mut problems);
        self.optimiser_problems(&mut problems);
        if self.lora.enabled {
            if self.lora.rank == 0 {
                problems.push("lora.rank must be at least 1".to_string());
            }
            if self.lora.alpha.is_nan() || self.lora.alpha <= 0.0 {
                problems.push(format!("lora.alpha must be > 0, found {}", self.lora.alpha));
            }
            if self.lora.groups.is_empty() {
                problems.push("lora.groups is empty: nothing would be adapted".to_string());
            }
        }
        if let Some(Err(e)) = self.grounding.as_ref().map(GroundingConfig::validate) {
            problems.push(e);
        }
        if problems.is_empty() {
            Ok(())
        } else {
            Err(problems.join("; "))
        }
    }

    /// Problems of the counts and the schedule's fractions.
    fn schedule_problems(&self, problems: &mut Vec<String>) {
        for (key, v) in [
            ("steps", self.steps),
            ("batch_size", self.batch_size),
            ("grad_accum", self.grad_accum),
            ("window", self.window),
            ("keep_last", self.keep_last),
            ("log_every", self.log_every),
            ("data.start_stride", self.data.start_stride),
        ] {
            if v == 0 {
                problems.push(format!("{key} must be at least 1"));
            }
        }
        for (key, v) in [
            ("warmup_frac", self.warmup_frac),
            ("warmup_start", self.warmup_start),
            ("lr_floor", self.lr_floor),
            ("tau_anneal_frac", self.tau_anneal_frac),
        ] {
            if !(0.0..=1.0).contains(&v) {
                problems.push(format!("{key} must be in [0, 1], found {v}"));
            }
        }
    }

    /// Problems of the optimiser's and the loss's settings.
    fn optimiser_problems(&self, problems: &mut Vec<String>) {
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            problems.push(format!("lr must be positive, found {}", self.lr));
        }
        if !(self.muon_lr > 0.0 && self.muon_lr.is_finite()) {
            problems.push(format!("muon_lr must be positive, found {}", self.muon_lr));
        }
        if !(0.0..1.0).contains(&self.muon_momentum) {
            problems.push(format!(
                "muon_momentum must be in [0, 1), found {}",
                self.muon_momentum
            ));
        }
        for (key, v) in [
            ("weight_decay", self.weight_decay),
            ("max_grad_norm", self.max_grad_norm),
            ("lambda_omega", self.lambda_omega),
            ("omega_target", self.omega_target),
            ("omega_follow", self.omega_follow),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                problems.push(format!("{key} must be >= 0, found {v}"));
            }
        }
        if let Some(r) = self
            .train_prune_ratios
            .iter()
            .find(|r| !(0.0..1.0).contains(*r))
        {
            problems.push(format!("train_prune_ratios must be in [0, 1), found {r}"));
        }
        if !(0.0..1.0).contains(&self.ava_from) {
            problems.push(format!(
                "ava_from must be in [0, 1), found {}",
                self.ava_from
            ));
        }
        if !(0.0..=1.0).contains(&self.train_prune_from) {
            problems.push(format!(
                "train_prune_from must be in [0, 1], found {}",
                self.train_prune_from
            ));
        }
        if self.adam_betas.iter().any(|b| !(0.0..1.0).contains(b)) {
            problems.push(format!(
                "adam_betas must be in [0, 1), found {:?}",
                self.adam_betas
            ));
        }
        if self.adam_eps.is_nan() || self.adam_eps <= 0.0 {
            problems.push(format!("adam_eps must be > 0, found {}", self.adam_eps));
        }
        if !(self.tau_start > 0.0 && self.tau_end > 0.0) {
            problems.push(format!(
                "tau_start and tau_end must be > 0, found {} and {}",
                self.tau_start, self.tau_end
            ));
        }
    }

    /// The settings a resumed run must share with the run it continues (everything but
    /// the bookkeeping keys), as a JSON object with sorted keys.
    pub fn resume_identity(&self) -> serde_json::Value {
        let mut v = serde_json::to_value(self).expect("TrainConfig always serialises");
        if let Some(obj) = v.as_object_mut() {
            for k in BOOKKEEPING_KEYS {
                obj.remove(k);
            }
        }
        v
    }

    /// A stable 64-bit FNV-1a hash of [`Self::resume_identity`], as 16 hex digits.
    pub fn config_hash(&self) -> String {
        let text = self.resume_identity().to_string();
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for b in text.bytes() {
            h ^= b as u64;
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
        format!("{h:016x}")
    }

    /// The share of visual tokens pruned at (0-based) optimiser step `step`
    /// ([`Self::train_prune_ratios`], from [`Self::train_prune_from`] of the steps on).
    pub fn prune_ratio_at(&self, step: usize) -> f64 {
        let from = (self.train_prune_from * self.steps as f64).ceil() as usize;
        match self.train_prune_ratios.len() {
            0 => 0.0,
            _ if step < from => 0.0,
            n => self.train_prune_ratios[step % n],
        }
    }

    /// Whether AVA's modulation is on at (0-based) optimiser step `step` (from
    /// [`Self::ava_from`] of the steps on).
    pub fn ava_on_at(&self, step: usize) -> bool {
        step >= (self.ava_from * self.steps as f64).ceil() as usize
    }

    /// Softmax temperature at (0-based) optimiser step `step`: from `tau_start`, reaching
    /// `tau_end` after the first `tau_anneal_frac` of the steps by [`Self::tau_schedule`],
    /// then held.
    pub fn tau_at(&self, step: usize) -> f64 {
        let span = self.tau_anneal_frac * self.steps as f64;
        if span <= 0.0 {
            return self.tau_end;
        }
        let p = (step as f64 / span).min(1.0);
        match self.tau_schedule {
            TauSchedule::Linear => self.tau_start + (self.tau_end - self.tau_start) * p,
            TauSchedule::Exponential => self.tau_start * (self.tau_end / self.tau_start).powf(p),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::TrainConfig;

    /// Purpose: both temperature schedules run from 1.0 at step 0 to 0.1 at the end of the
    /// annealing span and hold it; halfway the linear one is at the ends' arithmetic mean,
    /// the release's exponential one at their geometric mean, and at step 100 the latter is
    /// the release's formula max(0.1, exp(-alpha * 100)), alpha = -ln(0.1) / (0.8 * 1000).
    #[test]
    fn tau_follows_the_chosen_schedule() {
        let text = "steps = 1000\nbatch_size = 1\n[model]\npreset = \"tiny\"\n";
        let linear = TrainConfig::from_toml(text, "tau test").unwrap();
        let exponential = TrainConfig::from_toml(
            &format!("tau_schedule = \"exponential\"\n{text}"),
            "tau test",
        )
        .unwrap();
        assert_eq!(
            (linear.tau_start, linear.tau_end, linear.tau_anneal_frac),
            (1.0, 0.1, 0.8)
        );
        let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
        for cfg in [&linear, &exponential] {
            assert!(close(cfg.tau_at(0), 1.0) && close(cfg.tau_at(800), 0.1));
            assert!(close(cfg.tau_at(999), 0.1));
        }
        assert!(close(linear.tau_at(400), 0.55), "{}", linear.tau_at(400));
        assert!(close(exponential.tau_at(400), 0.1f64.sqrt()));
        let alpha = -(0.1f64.ln()) / (0.8 * 1000.0);
        assert!(close(exponential.tau_at(100), (-alpha * 100.0).exp()));
    }
}
