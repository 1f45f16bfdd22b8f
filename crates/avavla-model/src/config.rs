//! `VlaConfig`: every shape and switch of an AVA-VLA / OpenVLA-OFT model, read from TOML.
//!
//! One struct per component (vision branches, LLM, AVA module, action head) so that each
//! module takes exactly the part it needs. Presets live in `configs/models/*.toml` at the repository
//! root and are embedded into the binary, so `--preset NAME` works from any directory.
//! Unknown keys are rejected everywhere (`deny_unknown_fields`): a typo in a config is an
//! error, not a silently ignored setting.

use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};

/// Which ViT family a vision branch follows; decides the block layout and the
/// parameter names (timm's).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum VitKind {
    /// DINOv2: CLS + register tokens, LayerScale, exact GELU.
    Dinov2,
    /// SigLIP: no prefix tokens, no LayerScale, tanh-approximated GELU.
    Siglip,
}

/// The GELU of a ViT's MLP.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Gelu {
    /// Exact, `x * Phi(x)` (PyTorch's `nn.GELU()`).
    Erf,
    /// The tanh approximation.
    Tanh,
}

/// One ViT branch of the dual-branch vision backbone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VitConfig {
    pub kind: VitKind,
    pub hidden: usize,
    /// Number of transformer blocks in the checkpoint. Features come from the output of
    /// block `layers - 2` (the second-to-last), as in OpenVLA-OFT, so the last block is
    /// stored but never run.
    pub layers: usize,
    pub heads: usize,
    pub mlp_hidden: usize,
    /// Register tokens (DINOv2 only; 0 for SigLIP).
    #[serde(default)]
    pub registers: usize,
    /// LayerScale initial value for freshly initialised DINOv2 blocks.
    #[serde(default = "default_layer_scale_init")]
    pub layer_scale_init: f64,
    #[serde(default = "default_vit_eps")]
    pub norm_eps: f64,
    /// The MLP's GELU; absent = the family's usual one ([`VitConfig::gelu`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gelu: Option<Gelu>,
}

fn default_layer_scale_init() -> f64 {
    1.0
}
fn default_vit_eps() -> f64 {
    1e-6
}

impl VitConfig {
    /// The MLP's GELU: the configured one, else exact for DINOv2 and tanh for SigLIP (as in
    /// big_vision). timm's SigLIP, which OpenVLA-OFT runs, uses the exact one: the OFT loader
    /// and the `openvla-oft-7b` preset say so.
    pub fn gelu(&self) -> Gelu {
        self.gelu.unwrap_or(match self.kind {
            VitKind::Dinov2 => Gelu::Erf,
            VitKind::Siglip => Gelu::Tanh,
        })
    }

    /// Prefix tokens (CLS + registers) that are dropped from the features.
    pub fn prefix_tokens(&self) -> usize {
        match self.kind {
            VitKind::Dinov2 => 1 + self.registers,
            VitKind::Siglip => 0,
        }
    }
}

/// Llama / Qwen2 style decoder used with bidirectional attention.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LlmConfig {
    pub vocab_size: usize,
    pub hidden: usize,
    pub layers: usize,
    pub heads: usize,
    pub kv_heads: usize,
    pub mlp_hidden: usize,
    pub rope_theta: f64,
    pub rms_eps: f64,
    /// Qwen2 has biases on q/k/v projections, Llama has none.
    #[serde(default)]
    pub qkv_bias: bool,
}

impl LlmConfig {
    pub fn head_dim(&self) -> usize {
        self.hidden / self.heads
    }
}

/// Active Visual Attention module V and its score configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AvaConfig {
    /// d' < d, the width inside the AVA module (released code: d / 4).
    pub dim: usize,
    /// Width of the hidden layer of the image / text / state encoders (released: 512).
    pub encoder_hidden: usize,
    pub heads: usize,
    /// Hidden width of the recurrent-state MLP B (released: d / 2).
    pub state_mlp_hidden: usize,
    /// omega = bias + rho_0 * s_pos + rho_1 * s_neg.
    pub s_pos: f64,
    pub s_neg: f64,
    pub bias: f64,
    /// Softmax temperature of the score head at inference.
    pub tau: f64,
    /// Visual token indices (over all cameras) clamped to omega >= 1 ("sink" patches).
    #[serde(default)]
    pub sink_tokens: Vec<usize>,
    /// Index of the LLM layer whose output at the action positions feeds B.
    pub state_layer: usize,
    pub rope_theta: f64,
    /// Rotary position of the first state token in the cross-attention, counted after the
    /// L_I image positions (the release's `key_position_ids` start at L_I + 38).
    #[serde(default = "released_key_position_offset")]
    pub key_position_offset: usize,
    /// omega = 1 (no modulation) for the items whose r^{t-1} is the start state (all
    /// zeros: an episode's first step, a training window's first), where the module has no
    /// history to weigh the tokens by; pruning still ranks them by the score head. A
    /// departure from the release, which modulates the first step by the scores of a zero
    /// state. Off unless set.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub neutral_start: bool,
    /// A learned gate on the modulation: the LLM's attention uses U = 1 + g (omega - 1)
    /// with g = tanh(a), a the parameter `ava.gate` (one scalar), which starts at 0, so a
    /// fresh module leaves the LLM's attention as it was and the action loss sets how much
    /// of omega it uses. omega itself (what pruning ranks, L_omega and the reports read)
    /// is the score head's. A departure from the release, whose modulation is omega. Off
    /// unless set.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub gate: bool,
    /// The module reads its inputs (the visual and language tokens, r^{t-1}) detached, so
    /// that its losses (L_omega, L_follow) and the action loss through the modulation train
    /// the module only, not the vision tower, the LLM or the state MLP B it reads. Changes
    /// gradients, never a forward value. A departure from the release (trained end to
    /// end). Off unless set.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub detach_inputs: bool,
}

/// The released AVA module's gap between the image and the state rotary positions.
pub const RELEASED_KEY_POSITION_OFFSET: usize = 38;

fn released_key_position_offset() -> usize {
    RELEASED_KEY_POSITION_OFFSET
}

impl AvaConfig {
    /// The closed interval omega can take.
    pub fn omega_range(&self) -> (f64, f64) {
        let a = self.bias + self.s_pos;
        let b = self.bias + self.s_neg;
        (a.min(b), a.max(b))
    }
}

/// The MLPResNet L1-regression action head.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionHeadConfig {
    pub hidden: usize,
    pub blocks: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VlaConfig {
    pub name: String,
    /// Camera names in model order (e.g. third-person, wrist).
    pub cameras: Vec<String>,
    pub image_size: usize,
    pub patch_size: usize,
    /// L_c: actions per chunk.
    pub chunk_len: usize,
    /// D: action dimension.
    pub action_dim: usize,
    pub proprio_dim: usize,
    /// Hidden width of the projector's first layer (OFT: 4 x vision width).
    pub projector_hidden: usize,
    pub vision: Vec<VitConfig>,
    pub llm: LlmConfig,
    pub ava: AvaConfig,
    pub action_head: ActionHeadConfig,
    /// Active Visual Attention on: omega modulates every LLM layer.
    pub use_ava: bool,
    /// Action placeholders initialised from the recurrent state r^{t-1} instead of zeros.
    pub state_init: bool,
    /// FiLM (OpenVLA-OFT+): inside every ViT block, after attention, the activations are
    /// modulated by the mean prompt embedding, `x * (1 + scale(e)) + shift(e)`, so the
    /// visual features already depend on the instruction before the LLM sees them.
    #[serde(default)]
    pub film: bool,
    /// The pre-processing settings of the model's inputs (`[processor]`).
    #[serde(default, skip_serializing_if = "ProcessorConfig::is_default")]
    pub processor: ProcessorConfig,
}

/// How observations are turned into model inputs, beyond the model's shapes.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ProcessorConfig {
    /// A token id appended to every prompt unless it already ends with it. OpenVLA-OFT
    /// appends Llama's empty piece `"▁"` (29871) after `Out:`, as its training sequences
    /// have it before the actions.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub prompt_suffix_token: Option<u32>,
    /// Area of the centred square every camera image is cropped to (and resized back to
    /// `image_size` from) before the model: set by training with OpenVLA-OFT's random-crop
    /// augmentation (`[data] random_crop`), as OFT center-crops the models trained so.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub center_crop_area: Option<f64>,
}

impl ProcessorConfig {
    const KEYS: [&str; 2] = ["prompt_suffix_token", "center_crop_area"];

    pub fn is_default(&self) -> bool {
        *self == Self::default()
    }

    /// A model config's text with the processor's keys moved from the top level into
    /// `[processor]`, or `None` when none is at the top level.
    pub(crate) fn lift_top_level_keys(text: &str) -> std::result::Result<Option<String>, String> {
        let mut doc: toml::Table = text.parse().map_err(|e: toml::de::Error| e.to_string())?;
        if !Self::KEYS.iter().any(|k| doc.contains_key(*k)) {
            return Ok(None);
        }
        let mut table = match doc.remove("processor") {
            Some(toml::Value::Table(t)) => t,
            Some(_) => return Err("processor: expected a table".to_string()),
            None => toml::Table::new(),
        };
        for key in Self::KEYS {
            if let Some(v) = doc.remove(key) {
                if table.insert(key.to_string(), v).is_some() {
                    return Err(format!(
                        "{key} is set both at the top level and in [processor]"
                    ));
                }
            }
        }
        doc.insert("processor".to_string(), toml::Value::Table(table));
        Ok(Some(doc.to_string()))
    }
}

pub const PRESETS: &[(&str, &str)] = &[
    ("tiny", include_str!("../../../configs/models/tiny.toml")),
    ("small", include_str!("../../../configs/models/small.toml")),
    (
        "quickstart",
        include_str!("../../../configs/models/quickstart.toml"),
    ),
    (
        "qwen2.5-0.5b",
        include_str!("../../../configs/models/qwen2.5-0.5b.toml"),
    ),
    (
        "openvla-oft-7b",
        include_str!("../../../configs/models/openvla-oft-7b.toml"),
    ),
];

impl VlaConfig {
    pub fn preset(name: &str) -> Result<Self> {
        let text = PRESETS
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, t)| *t)
            .ok_or_else(|| ModelError::UnknownPreset {
                name: name.to_string(),
                known: PRESETS.iter().map(|(n, _)| n.to_string()).collect(),
            })?;
        Self::from_toml(text, &format!("preset {name}"))
    }

    /// Parses and validates a model config. The processor's keys at the top level (where
    /// checkpoints written before `[processor]` existed keep them) are read into it.
    pub fn from_toml(text: &str, origin: &str) -> Result<Self> {
        let error = |message| ModelError::Config {
            origin: origin.to_string(),
            message,
        };
        let migrated = ProcessorConfig::lift_top_level_keys(text).map_err(error)?;
        parse_toml(migrated.as_deref().unwrap_or(text), Self::validate).map_err(error)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("VlaConfig always serialises")
    }

    /// Patches per side of one camera image.
    pub fn grid(&self) -> usize {
        self.image_size / self.patch_size
    }

    pub fn patches_per_image(&self) -> usize {
        self.grid() * self.grid()
    }

    /// L_I: visual tokens over all cameras.
    pub fn visual_tokens(&self) -> usize {
        self.patches_per_image() * self.cameras.len()
    }

    /// L_A = L_c * D: action placeholder positions.
    pub fn action_tokens(&self) -> usize {
        self.chunk_len * self.action_dim
    }

    /// Width of a visual token after the branches are concatenated per patch.
    pub fn vision_dim(&self) -> usize {
        self.vision.iter().map(|v| v.hidden).sum()
    }

    /// True when the recurrent state r is used by any part of the model.
    pub fn recurrent(&self) -> bool {
        self.use_ava || self.state_init
    }

    fn validate(&self) -> std::result::Result<(), String> {
        let mut problems = Vec::new();
        if self.cameras.is_empty() {
            problems.push("cameras: at least one camera is needed".to_string());
        }
        if self.patch_size == 0 || !self.image_size.is_multiple_of(self.patch_size) {
            problems.push(format!(
                "image_size {} is not a multiple of patch_size {}",
                self.image_size, self.patch_size
            ));
        }
        if self.vision.is_empty() || self.vision.len() > 2 {
            problems.push(format!(
                "vision: one or two ViT branches are supported (featurizer, fused_featurizer), found {}",
                self.vision.len()
            ));
        }
        for (i, v) in self.vision.iter().enumerate() {
            if v.layers < 2 {
                problems.push(format!(
                    "vision[{i}].layers = {}: features come from the second-to-last block, so at least 2 are needed",
                    v.layers
                ));
            }
            if v.heads == 0 || !v.hidden.is_multiple_of(v.heads) {
                problems.push(format!(
                    "vision[{i}]: hidden {} not divisible by heads {}",
                    v.hidden, v.heads
                ));
            }
        }
        let l = &self.llm;
        if l.heads == 0 || !l.hidden.is_multiple_of(l.heads) || !l.head_dim().is_multiple_of(2) {
            problems.push(format!(
                "llm: hidden {} must split into {} heads of even width",
                l.hidden, l.heads
            ));
        }
        if l.kv_heads == 0 || !l.heads.is_multiple_of(l.kv_heads) {
            problems.push(format!(
                "llm: heads {} not a multiple of kv_heads {}",
                l.heads, l.kv_heads
            ));
        }
        let a = &self.ava;
        if a.heads == 0 || !a.dim.is_multiple_of(a.heads) || !(a.dim / a.heads).is_multiple_of(2) {
            problems.push(format!(
                "ava: dim {} must split into {} heads of even width",
                a.dim, a.heads
            ));
        }
        if a.state_layer >= l.layers {
            problems.push(format!(
                "ava.state_layer {} out of range: the LLM has {} layers",
                a.state_layer, l.layers
            ));
        }
        if a.tau.is_nan() || a.tau <= 0.0 {
            problems.push(format!("ava.tau must be > 0, found {}", a.tau));
        }
        if let Some(bad) = a.sink_tokens.iter().find(|&&i| i >= self.visual_tokens()) {
            problems.push(format!(
                "ava.sink_tokens: index {bad} out of range for {} visual tokens",
                self.visual_tokens()
            ));
        }
        if self.chunk_len == 0 || self.action_dim == 0 || self.proprio_dim == 0 {
            problems.push("chunk_len, action_dim and proprio_dim must be > 0".to_string());
        }
        if problems.is_empty() {
            Ok(())
        } else {
            Err(problems.join("; "))
        }
    }
}

/// Parses a TOML document into a config and checks it with `validate`; the message says
/// what does not parse or which settings are wrong (every config type of avavla reads its
/// files this way).
pub fn parse_toml<T: serde::de::DeserializeOwned>(
    text: &str,
    validate: impl FnOnce(&T) -> std::result::Result<(), String>,
) -> std::result::Result<T, String> {
    let cfg: T = toml::from_str(text).map_err(|e| e.to_string())?;
    validate(&cfg)?;
    Ok(cfg)
}
