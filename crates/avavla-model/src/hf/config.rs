//! The HF `config.json` of an OpenVLA-OFT checkpoint (prismatic's `OpenVLAConfig`) and its
//! `preprocessor_config.json` (`PrismaticImageProcessor`), turned into a [`VlaConfig`].
//!
//! `config.json` names the vision backbones by timm id (`timm_model_ids`), whose dimensions
//! timm fixes; the tensors have the final say: width, depth, MLP width, registers, patch
//! size and patch grid of each branch are read from the tensors' shapes, and the head count
//! follows the family's head size (DINOv2 ViT-L/14: 64, SigLIP so400m/14: 72), so a shrunk
//! model loads too. The LLM's shape comes from `text_config`, whose missing keys take
//! `transformers.LlamaConfig`'s defaults (HF saves only the keys that differ from them).
//! Sizes that no file records (cameras, chunk length) come from [`HfOptions`]. An AVA-VLA
//! checkpoint (one with the release's generator file) turns on AVA and the state-based
//! initialisation, with the module's widths from its tensors ([`checkpoint_ava`]).

use std::path::Path;

use serde::Deserialize;

use super::generator::{self, HEAD_DIM};
use super::weights::{Shapes, Weights};
use super::{AvaOptions, HfOptions, CONFIG_JSON, LIBERO_SINK_TOKENS, PREPROCESSOR_JSON};
use crate::config::{
    ActionHeadConfig, AvaConfig, Gelu, LlmConfig, ProcessorConfig, VitConfig, VitKind, VlaConfig,
    RELEASED_KEY_POSITION_OFFSET,
};
use crate::error::{ModelError, Result};
use crate::vit::{pixel_mean_std, BRANCH_PREFIXES};

/// The fields of prismatic's `OpenVLAConfig` that decide the network; the others (norm
/// statistics, action bins, ...) are not needed here.
#[derive(Debug, Clone, Deserialize)]
pub struct OpenVlaConfig {
    pub model_type: String,
    pub vision_backbone_id: String,
    pub llm_backbone_id: String,
    pub use_fused_vision_backbone: bool,
    pub timm_model_ids: Vec<String>,
    pub image_sizes: Vec<usize>,
    #[serde(default)]
    pub timm_override_act_layers: Vec<Option<String>>,
    pub text_config: TextConfig,
}

/// `text_config`: a `transformers.LlamaConfig` (4.40.1); absent keys take its defaults.
#[derive(Debug, Clone, Deserialize)]
#[serde(default)]
pub struct TextConfig {
    pub model_type: String,
    pub vocab_size: usize,
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub num_key_value_heads: Option<usize>,
    pub hidden_act: String,
    pub rms_norm_eps: f64,
    pub rope_theta: f64,
    pub attention_bias: bool,
    pub rope_scaling: Option<serde_json::Value>,
}

impl Default for TextConfig {
    /// `LlamaConfig()` of transformers 4.40.1 (Llama-2 7B, but with `rms_norm_eps = 1e-6`).
    fn default() -> Self {
        Self {
            model_type: "llama".to_string(),
            vocab_size: 32000,
            hidden_size: 4096,
            intermediate_size: 11008,
            num_hidden_layers: 32,
            num_attention_heads: 32,
            num_key_value_heads: None,
            hidden_act: "silu".to_string(),
            rms_norm_eps: 1e-6,
            rope_theta: 10000.0,
            attention_bias: false,
            rope_scaling: None,
        }
    }
}

/// The fields of `preprocessor_config.json` that decide the pixels.
#[derive(Debug, Clone, Deserialize)]
pub struct PreprocessorConfig {
    pub image_resize_strategy: String,
    /// (channels, height, width) per branch.
    pub input_sizes: Vec<[usize; 3]>,
    pub interpolations: Vec<String>,
    pub means: Vec<[f64; 3]>,
    pub stds: Vec<[f64; 3]>,
}

/// Reads and parses a JSON file; the error names it.
pub fn read_json<T: serde::de::DeserializeOwned>(dir: &Path, name: &str) -> Result<T> {
    let path = dir.join(name);
    let text = std::fs::read_to_string(&path).map_err(|e| ModelError::io(&path, e))?;
    serde_json::from_str(&text).map_err(|e| config_error(dir, name, e.to_string()))
}

fn config_error(dir: &Path, file: &str, message: impl Into<String>) -> ModelError {
    ModelError::Config {
        origin: dir.join(file).display().to_string(),
        message: message.into(),
    }
}

/// The ViT family of a timm model id, and its head size.
fn vit_family(timm_id: &str) -> Option<(VitKind, usize)> {
    if timm_id.starts_with("vit_large_patch14_reg4_dinov2") {
        Some((VitKind::Dinov2, 64))
    } else if timm_id.starts_with("vit_so400m_patch14_siglip") {
        Some((VitKind::Siglip, 72))
    } else {
        None
    }
}

/// Reads a shape from `shapes`, or says which tensor is missing.
fn shape<'a>(shapes: &'a Shapes, name: &str) -> std::result::Result<&'a [usize], String> {
    shapes
        .get(name)
        .map(Vec::as_slice)
        .ok_or_else(|| format!("missing tensor {name}"))
}

/// Indices `N` of the `{prefix}.N.` tensors (blocks, layers): their count, checked to be
/// 0..count.
fn count_indexed(shapes: &Shapes, prefix: &str) -> std::result::Result<usize, String> {
    let mut seen: Vec<usize> = shapes
        .keys()
        .filter_map(|k| k.strip_prefix(prefix)?.split('.').next()?.parse().ok())
        .collect();
    seen.sort_unstable();
    seen.dedup();
    if seen.iter().enumerate().any(|(i, &n)| i != n) {
        return Err(format!(
            "{prefix}N: indices {seen:?} are not 0..{}",
            seen.len()
        ));
    }
    Ok(seen.len())
}

/// One branch from its tensors: (config, patch size, patches per side).
fn vit_from_tensors(
    prefix: &str,
    timm_id: &str,
    shapes: &Shapes,
) -> std::result::Result<(VitConfig, usize, usize), String> {
    let (kind, head_size) = vit_family(timm_id).ok_or_else(|| {
        format!("timm model {timm_id:?} is not supported (DINOv2 ViT-L/14 reg4 and SigLIP so400m/14 are)")
    })?;
    let patch_name = format!("{prefix}.patch_embed.proj.weight");
    let &[hidden, 3, p, q] = shape(shapes, &patch_name)? else {
        return Err(format!("tensor {patch_name}: expected (hidden, 3, p, p)"));
    };
    let pos_name = format!("{prefix}.pos_embed");
    let &[1, patches, _] = shape(shapes, &pos_name)? else {
        return Err(format!("tensor {pos_name}: expected (1, patches, hidden)"));
    };
    let grid = (patches as f64).sqrt().round() as usize;
    if p != q || grid * grid != patches {
        return Err(format!(
            "{patch_name} / {pos_name}: patches must be square on a square grid, found {p}x{q} patches, {patches} positions"
        ));
    }
    if !hidden.is_multiple_of(head_size) {
        return Err(format!(
            "{patch_name}: width {hidden} is not a multiple of the family's head size {head_size}"
        ));
    }
    let registers = match shapes.get(&format!("{prefix}.reg_token")) {
        Some(s) => s[1],
        None => 0,
    };
    let mlp_hidden = shape(shapes, &format!("{prefix}.blocks.0.mlp.fc1.weight"))?[0];
    let cfg = VitConfig {
        kind,
        hidden,
        layers: count_indexed(shapes, &format!("{prefix}.blocks."))?,
        heads: hidden / head_size,
        mlp_hidden,
        registers,
        layer_scale_init: 1.0,
        // timm's ViTs: LayerNorm eps 1e-6 and nn.GELU (exact) for both families.
        norm_eps: 1e-6,
        gelu: Some(Gelu::Erf),
    };
    Ok((cfg, p, grid))
}

/// The vision branches, the common patch size and the image size.
fn vision(
    hf: &OpenVlaConfig,
    shapes: &Shapes,
) -> std::result::Result<(Vec<VitConfig>, usize, usize), String> {
    if !hf.use_fused_vision_backbone || hf.timm_model_ids.len() != 2 {
        return Err(format!(
            "only the fused two-backbone vision of OpenVLA-OFT is supported (use_fused_vision_backbone = {}, {} timm ids)",
            hf.use_fused_vision_backbone,
            hf.timm_model_ids.len()
        ));
    }
    if let Some(act) = hf.timm_override_act_layers.iter().flatten().next() {
        return Err(format!("timm_override_act_layers {act:?} is not supported"));
    }
    let mut branches = Vec::new();
    let mut sizes = Vec::new();
    for (i, (id, prefix)) in hf.timm_model_ids.iter().zip(BRANCH_PREFIXES).enumerate() {
        let (cfg, patch, grid) = vit_from_tensors(prefix, id, shapes)?;
        let image = patch * grid;
        if hf.image_sizes.get(i).is_some_and(|&s| s != image) {
            return Err(format!(
                "image_sizes[{i}] = {} but the tensors of {prefix} make {grid}x{grid} patches of {patch} = {image} px",
                hf.image_sizes[i]
            ));
        }
        branches.push(cfg);
        sizes.push((patch, image));
    }
    if sizes[0] != sizes[1] {
        return Err(format!(
            "the two backbones need one patch and image size, found {:?} and {:?}",
            sizes[0], sizes[1]
        ));
    }
    Ok((branches, sizes[0].0, sizes[0].1))
}

fn llm(t: &TextConfig) -> std::result::Result<LlmConfig, String> {
    if t.model_type != "llama" || t.hidden_act != "silu" || t.rope_scaling.is_some() {
        return Err(format!(
            "text_config: only a Llama LLM with SiLU and no rope scaling is supported (model_type {:?}, hidden_act {:?}, rope_scaling {:?})",
            t.model_type, t.hidden_act, t.rope_scaling
        ));
    }
    Ok(LlmConfig {
        vocab_size: t.vocab_size,
        hidden: t.hidden_size,
        layers: t.num_hidden_layers,
        heads: t.num_attention_heads,
        kv_heads: t.num_key_value_heads.unwrap_or(t.num_attention_heads),
        mlp_hidden: t.intermediate_size,
        rope_theta: t.rope_theta,
        rms_eps: t.rms_norm_eps,
        qkv_bias: t.attention_bias,
    })
}

/// The MLPResNet head from its tensors: (config, action dim).
fn action_head(
    w: &Weights,
    llm_dim: usize,
) -> std::result::Result<(ActionHeadConfig, usize), String> {
    let (fc1, fc2) = (
        "action_head.model.fc1.weight",
        "action_head.model.fc2.weight",
    );
    let &[hidden, input] = shape(w.shapes(), fc1)? else {
        return Err(format!(
            "{}: tensor {fc1}: expected a matrix",
            w.origin(fc1)
        ));
    };
    let action_dim = shape(w.shapes(), fc2)?[0];
    if input != action_dim * llm_dim {
        return Err(format!(
            "{}: tensor {fc1} reads {input} features, but {fc2} makes {action_dim} actions and the LLM width is {llm_dim} ({action_dim} x {llm_dim} expected)",
            w.origin(fc1)
        ));
    }
    let blocks = count_indexed(w.shapes(), "action_head.model.mlp_resnet_blocks.")?;
    Ok((ActionHeadConfig { hidden, blocks }, action_dim))
}

/// The AVA settings of the released AVA-VLA for an LLM of this size (unused while
/// `use_ava` and `state_init` are off, as for an OFT checkpoint, but part of every config).
fn released_ava(llm: &LlmConfig, opts: &AvaOptions) -> AvaConfig {
    let dim = (llm.hidden / 4).max(2);
    AvaConfig {
        dim,
        encoder_hidden: dim / 2,
        heads: (dim / HEAD_DIM).max(1),
        state_mlp_hidden: llm.hidden / 2,
        s_pos: opts.score.0,
        s_neg: opts.score.1,
        bias: opts.score.2,
        tau: 0.1,
        sink_tokens: Vec::new(),
        state_layer: llm.layers.saturating_sub(2),
        rope_theta: 10000.0,
        key_position_offset: RELEASED_KEY_POSITION_OFFSET,
        neutral_start: false,
        gate: false,
        detach_inputs: false,
    }
}

/// The AVA config of an AVA-VLA checkpoint (one with the release's generator file): widths
/// from its tensors, the key positions from its buffers, score and sinks from `opts`.
/// `(visual, action)` tokens and `cameras` are the model's.
fn checkpoint_ava(
    w: &Weights,
    llm: &LlmConfig,
    opts: &AvaOptions,
    (visual, action, cameras): (usize, usize, usize),
) -> std::result::Result<Option<AvaConfig>, String> {
    let Some((path, buffers)) = w.generator_buffers() else {
        return Ok(None);
    };
    let mut a = released_ava(llm, opts);
    let file = w.origin("ava.image2embed.3.weight");
    a.dim = shape(w.shapes(), "ava.image2embed.3.weight")?[0];
    a.encoder_hidden = shape(w.shapes(), "ava.image2embed.0.weight")?[0];
    a.state_mlp_hidden = shape(w.shapes(), "recurrent_state_mlp.0.weight")?[0];
    if !a.dim.is_multiple_of(HEAD_DIM) {
        return Err(format!(
            "{file}: width {} of the AVA module is not a multiple of the release's head size {HEAD_DIM}",
            a.dim
        ));
    }
    a.heads = a.dim / HEAD_DIM;
    a.key_position_offset =
        generator::key_position_offset(path, buffers, (visual, action, cameras), a.rope_theta)
            .map_err(|e| e.to_string())?;
    a.sink_tokens = opts
        .sink_tokens
        .clone()
        .unwrap_or_else(|| LIBERO_SINK_TOKENS.to_vec());
    if let Some(bad) = a.sink_tokens.iter().find(|&&i| i >= visual) {
        return Err(format!(
            "AVA sink token {bad} is out of range for the model's {visual} visual tokens \
             (the release's LIBERO sinks {LIBERO_SINK_TOKENS:?} are for 2 x 16 x 16): \
             give the sinks of this model (--ava-sink-tokens)"
        ));
    }
    Ok(Some(a))
}

/// The llama family's `"▁"` piece, which OpenVLA-OFT's `predict_action` appends to every
/// prompt (hard-coded there as 29871).
pub const LLAMA_EMPTY_PIECE: u32 = 29871;

/// The model config of an OpenVLA-OFT checkpoint directory from its `config.json` and the
/// shapes of its tensors.
pub fn derive(
    dir: &Path,
    hf: &OpenVlaConfig,
    weights: &Weights,
    opts: &HfOptions,
) -> Result<VlaConfig> {
    let shapes = weights.shapes();
    let bad = |m: String| config_error(dir, CONFIG_JSON, m);
    if hf.model_type != "openvla" || !hf.llm_backbone_id.starts_with("llama2") {
        return Err(bad(format!(
            "model_type {:?} with llm_backbone_id {:?}: only OpenVLA on Llama-2 is supported",
            hf.model_type, hf.llm_backbone_id
        )));
    }
    let (vision, patch_size, image_size) = vision(hf, shapes).map_err(&bad)?;
    let llm = llm(&hf.text_config).map_err(&bad)?;
    let (action_head, action_dim) = action_head(weights, llm.hidden).map_err(&bad)?;
    let proprio_dim = shape(shapes, "proprio_projector.fc1.weight").map_err(&bad)?[1];
    let projector_hidden = shape(shapes, "projector.fc1.weight").map_err(&bad)?[0];
    let name = dir.file_name().map_or("openvla-oft".to_string(), |n| {
        n.to_string_lossy().into_owned()
    });
    let visual_tokens = opts.cameras.len() * (image_size / patch_size).pow(2);
    let tokens = (
        visual_tokens,
        opts.chunk_len * action_dim,
        opts.cameras.len(),
    );
    let ava = checkpoint_ava(weights, &llm, &opts.ava, tokens).map_err(&bad)?;
    let is_ava = ava.is_some();
    let cfg = VlaConfig {
        name,
        cameras: opts.cameras.clone(),
        image_size,
        patch_size,
        chunk_len: opts.chunk_len,
        action_dim,
        proprio_dim,
        projector_hidden,
        vision,
        ava: ava.unwrap_or_else(|| released_ava(&llm, &opts.ava)),
        llm,
        action_head,
        use_ava: is_ava,
        state_init: is_ava,
        film: false,
        processor: ProcessorConfig {
            prompt_suffix_token: Some(LLAMA_EMPTY_PIECE),
            center_crop_area: None,
        },
    };
    // Round trip through TOML: the same checks as any other config.
    VlaConfig::from_toml(&cfg.to_toml(), &dir.join(CONFIG_JSON).display().to_string())
}

/// Checks `preprocessor_config.json` against what the model does with pixels: one entry
/// per branch at the image size, `resize-naive` with bicubic resampling, and each family's
/// normalisation.
pub fn check_preprocessor(dir: &Path, pre: &PreprocessorConfig, cfg: &VlaConfig) -> Result<()> {
    let bad = |m: String| Err(config_error(dir, PREPROCESSOR_JSON, m));
    if pre.image_resize_strategy != "resize-naive" {
        return bad(format!(
            "image_resize_strategy {:?} is not supported (resize-naive is)",
            pre.image_resize_strategy
        ));
    }
    let n = cfg.vision.len();
    if [
        pre.input_sizes.len(),
        pre.interpolations.len(),
        pre.means.len(),
        pre.stds.len(),
    ] != [n; 4]
    {
        return bad(format!(
            "expected one input size, interpolation, mean and std per backbone ({n})"
        ));
    }
    for (i, vit) in cfg.vision.iter().enumerate() {
        let s = cfg.image_size;
        if pre.input_sizes[i] != [3, s, s] {
            return bad(format!(
                "input_sizes[{i}] = {:?}, the model takes [3, {s}, {s}]",
                pre.input_sizes[i]
            ));
        }
        if pre.interpolations[i] != "bicubic" {
            return bad(format!(
                "interpolations[{i}] = {:?}: only bicubic is supported",
                pre.interpolations[i]
            ));
        }
        let (mean, std) = pixel_mean_std(vit.kind);
        let close =
            |a: &[f64; 3], b: &[f32; 3]| a.iter().zip(b).all(|(x, &y)| (x - y as f64).abs() < 1e-6);
        if !close(&pre.means[i], &mean) || !close(&pre.stds[i], &std) {
            return bad(format!(
                "means[{i}] / stds[{i}] = {:?} / {:?}: a {:?} branch normalises with {mean:?} / {std:?}",
                pre.means[i], pre.stds[i], vit.kind
            ));
        }
    }
    Ok(())
}
