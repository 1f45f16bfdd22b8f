//! `avavla export`: any checkpoint avavla loads, written in the layout OpenVLA-OFT's
//! `vla-scripts/finetune.py` writes, so that the reference PyTorch code runs it:
//! `config.json` (prismatic's `OpenVLAConfig`), `preprocessor_config.json`, the merged
//! model in safetensors (shards of at most [`ExportOptions::max_shard_bytes`] with
//! `model.safetensors.index.json`, or one `model.safetensors`),
//! `action_head--{step}_checkpoint.pt` / `proprio_projector--{step}_checkpoint.pt`
//! (`torch.save`d DDP state dicts, keys prefixed `module.`), `dataset_statistics.json` and
//! the tokenizer files.
//!
//! Only what the reference can rebuild is written. Its model classes construct:
//! - the vision backbones from their timm ids (DINOv2 ViT-L/14 reg4 and SigLIP so400m/14),
//!   whose sizes timm fixes: a checkpoint with other ViT widths, depths or MLP widths loads
//!   in the reference only with timm's `create_model` patched to those sizes (as
//!   `tools/fixtures/make_oft_fixture.py::shrink_timm` does for the tiny fixture); the
//!   head size, registers, GELU and LayerNorm eps of each family are checked here;
//! - the Llama LLM from `text_config` (any size);
//! - the projector with a first layer of 4 x the fused vision width;
//! - the action head (`L1RegressionActionHead`: 2 MLPResNet blocks of the LLM's width) and
//!   the proprio projector from the constants of one robot platform (`prismatic/vla/
//!   constants.py`: chunk, action and proprio sizes of LIBERO, ALOHA or BRIDGE).
//!
//! Tensors the reference builds but no action depends on (the last ViT block, whose input
//! is the features, the ViTs' final norms, SigLIP's pooling head, `lm_head`) are written as
//! zeros when the source lacks them, as a checkpoint trained here does.
//!
//! An AVA model also gets the AVA-VLA release's `vision_attn_weight_generator--{step}_checkpoint.pt`
//! (its `AttentionWeightGenerator`'s state dict with the buffers it keeps, [`generator`]);
//! the release's module fixes every width but d' from the LLM's ([`ava_problems`]). Its
//! score config, sink tokens and temporal feature layer are evaluation arguments there,
//! in no file: [`ExportReport::ava`] names them.
//!
//! Anything else is refused with what differs, before a file is written: FiLM, a Qwen2
//! LLM, another prompt convention than Llama's. The tensors are written in f32 by default (the exported
//! model is then exactly ours); bf16, as finetune.py saves (model and action head bf16, the
//! proprio projector f32), rounds weights trained here in f32 but keeps an OFT source's
//! bf16 weights exactly.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use serde_json::{json, Value};

use super::config::LLAMA_EMPTY_PIECE;
use super::generator::{self, HEAD_DIM};
use super::weights::{component_file, Step, COMPONENTS, INDEX_FILE};
use super::{is_hf_checkpoint, HfCheckpoint, HfOptions, CONFIG_JSON, PREPROCESSOR_JSON};
use crate::checkpoint::{read_config_and_tokenizer, tensor_problems, TOKENIZER_FILE, WEIGHTS_FILE};
use crate::config::{Gelu, VitKind, VlaConfig};
use crate::error::{ModelError, Result};
use crate::vit::{pixel_mean_std, BRANCH_PREFIXES};

use avavla_data::STATISTICS_FILE;
/// Tokenizer files of an OFT directory besides `tokenizer.json`, copied when the source has
/// them.
const TOKENIZER_EXTRAS: [&str; 3] = [
    "tokenizer_config.json",
    "special_tokens_map.json",
    "generation_config.json",
];
/// The timm ids and head sizes of OFT's `dinosiglip-vit-so-224px` backbone, in branch order.
const TIMM_IDS: [(&str, VitKind, usize, usize); 2] = [
    (
        "vit_large_patch14_reg4_dinov2.lvd142m",
        VitKind::Dinov2,
        64,
        4,
    ),
    ("vit_so400m_patch14_siglip_224", VitKind::Siglip, 72, 0),
];
/// (platform, NUM_ACTIONS_CHUNK, ACTION_DIM, PROPRIO_DIM) of `prismatic/vla/constants.py`.
const PLATFORMS: [(&str, usize, usize, usize); 3] = [
    ("LIBERO", 8, 7, 8),
    ("ALOHA", 25, 14, 14),
    ("BRIDGE", 5, 7, 7),
];
/// The component finetune.py saves in f32 whatever the model's dtype.
const PROPRIO_PROJECTOR: &str = "proprio_projector";
/// OpenVLA's `<PAD>` token, added after Llama-2's 32000 pieces.
const PAD_TOKEN_ID: usize = 32000;

#[derive(Debug, Clone)]
pub struct ExportOptions {
    /// For an OFT source, the step whose components are read (and named so); for avavla's
    /// layout, which records none, the step in the `.pt` file names. `None`: an OFT
    /// directory's newest step (`latest` when it has only those files), 0 for avavla's.
    pub step: Option<u64>,
    /// dtype of the written tensors: F32, or BF16 as finetune.py saves (the merged model and
    /// the action head; the proprio projector stays f32).
    pub dtype: DType,
    /// Largest shard of the merged model, in bytes (HF's default is 5 GB).
    pub max_shard_bytes: u64,
}

impl Default for ExportOptions {
    fn default() -> Self {
        Self {
            step: None,
            dtype: DType::F32,
            max_shard_bytes: 5_000_000_000,
        }
    }
}

/// What was written.
#[derive(Debug, Clone)]
pub struct ExportReport {
    /// The step in the component file names.
    pub step: Step,
    pub shards: usize,
    pub tensors: usize,
    /// The platform of `prismatic/vla/constants.py` the sizes match.
    pub platform: &'static str,
    /// Files the reference reads that the source did not have (not written).
    pub missing: Vec<String>,
    /// Tensors the reference builds but no action depends on (the last ViT blocks, the
    /// ViTs' final norms and SigLIP's pooling head, `lm_head`), which the source did not
    /// have and were written as zeros.
    pub zero_filled: Vec<String>,
    /// For an AVA model: the settings the release's evaluation must be given (its
    /// `score_config`, `sink_ids`), which no file records.
    pub ava: Option<crate::config::AvaConfig>,
}

/// The source checkpoint (its config and tokenizer checked): config, every tensor (f32)
/// and its step.
struct Source {
    cfg: VlaConfig,
    tensors: HashMap<String, Tensor>,
    step: Step,
}

fn error(dir: &Path, message: impl Into<String>) -> ModelError {
    ModelError::Checkpoint {
        dir: dir.to_path_buf(),
        message: message.into(),
    }
}

fn read_source(dir: &Path, step: Option<u64>) -> Result<Source> {
    let dev = Device::Cpu;
    if is_hf_checkpoint(dir) {
        let opts = HfOptions {
            step,
            // The sinks are an evaluation setting, in no file: none are needed to export.
            ava: super::AvaOptions {
                sink_tokens: Some(Vec::new()),
                ..super::AvaOptions::default()
            },
            ..HfOptions::default()
        };
        let ckpt = HfCheckpoint::open(dir, &opts)?;
        let tensors = ckpt.tensors(&dev)?;
        let step = ckpt.step;
        return Ok(Source {
            cfg: ckpt.cfg,
            tensors,
            step,
        });
    }
    let (cfg, _) = read_config_and_tokenizer(dir)?;
    let path = dir.join(WEIGHTS_FILE);
    let tensors = candle_core::safetensors::load(&path, &dev)
        .map_err(|e| error(dir, format!("{WEIGHTS_FILE}: {e}")))?;
    let shapes = tensors
        .iter()
        .map(|(k, t)| (k.clone(), t.dims().to_vec()))
        .collect();
    let problems = tensor_problems(&cfg, &shapes, |_| String::new())?;
    if !problems.is_empty() {
        return Err(error(
            dir,
            format!(
                "{WEIGHTS_FILE} does not match its config:\n  {}",
                problems.join("\n  ")
            ),
        ));
    }
    let tensors = tensors
        .into_iter()
        .map(|(k, t)| Ok((k, t.to_dtype(DType::F32)?)))
        .collect::<Result<_>>()?;
    Ok(Source {
        cfg,
        tensors,
        step: Step::Number(step.unwrap_or(0)),
    })
}

/// The vision checks of [`reference_problems`].
fn vision_problems(cfg: &VlaConfig, p: &mut Vec<String>) {
    if cfg.vision.len() != 2 {
        p.push(format!(
            "{} vision branches: OFT's fused backbone has two (DINOv2, SigLIP)",
            cfg.vision.len()
        ));
    }
    for ((v, (id, kind, head, registers)), prefix) in
        cfg.vision.iter().zip(TIMM_IDS).zip(BRANCH_PREFIXES)
    {
        if v.kind != kind
            || v.heads * head != v.hidden
            || v.registers != registers
            || v.gelu() != Gelu::Erf
            || v.norm_eps != 1e-6
        {
            p.push(format!(
                "{prefix}: timm's {id} is a {kind:?} ViT with heads of {head}, {registers} registers, \
                 exact GELU and LayerNorm eps 1e-6; found {:?}, {} heads over width {}, {} registers, \
                 {:?} GELU, eps {}",
                v.kind, v.heads, v.hidden, v.registers, v.gelu(), v.norm_eps
            ));
        }
    }
    if cfg.patch_size != 14 {
        p.push(format!(
            "patch_size {}: both timm backbones have patches of 14",
            cfg.patch_size
        ));
    }
}

/// The AVA checks of [`reference_problems`]: the release's `AttentionWeightGenerator`
/// fixes all widths but d' (`embed_dim`) from the LLM's, always runs both AVA and the
/// state-based initialisation, and builds its rotary tables for 1,152 positions.
fn ava_problems(cfg: &VlaConfig, p: &mut Vec<String>) {
    let (a, d) = (&cfg.ava, cfg.llm.hidden);
    if cfg.use_ava != cfg.state_init {
        p.push(format!(
            "use_ava = {}, state_init = {}: the AVA-VLA release's module runs both or neither",
            cfg.use_ava, cfg.state_init
        ));
    }
    let want = (a.dim / HEAD_DIM, a.dim / 2, d / 2, 10000.0);
    if !a.dim.is_multiple_of(HEAD_DIM)
        || (a.heads, a.encoder_hidden, a.state_mlp_hidden, a.rope_theta) != want
    {
        p.push(format!(
            "ava: dim {}, {} heads, encoder_hidden {}, state_mlp_hidden {}, rope_theta {}: the \
             release's module has heads of {HEAD_DIM}, encoders of dim / 2, B of the LLM's width / 2 \
             ({}) and theta 10000",
            a.dim, a.heads, a.encoder_hidden, a.state_mlp_hidden, a.rope_theta, d / 2
        ));
    }
    let last = cfg.visual_tokens() + a.key_position_offset + cfg.action_tokens();
    if last > generator::ROPE_ROWS {
        p.push(format!(
            "ava: the state tokens' rotary positions reach {last}, past the release's {} rows",
            generator::ROPE_ROWS
        ));
    }
    if a.gate || a.neutral_start {
        p.push(format!(
            "ava: gate = {}, neutral_start = {}: avavla's departures; the release's module \
             modulates by omega at every step",
            a.gate, a.neutral_start
        ));
    }
    if a.state_layer + 2 != cfg.llm.layers {
        p.push(format!(
            "ava.state_layer {}: the release's evaluation reads layer -2 ({} of {})",
            a.state_layer,
            cfg.llm.layers.saturating_sub(2),
            cfg.llm.layers
        ));
    }
}

/// Everything about `cfg` that the reference cannot rebuild, one line each, and the
/// platform its sizes match.
fn reference_problems(cfg: &VlaConfig) -> (Vec<String>, Option<&'static str>) {
    let mut p = Vec::new();
    if cfg.use_ava || cfg.state_init {
        ava_problems(cfg, &mut p);
    }
    if cfg.film {
        p.push("film = true: OFT+'s FiLM vision backbone is not exported".to_string());
    }
    vision_problems(cfg, &mut p);
    let fused: usize = cfg.vision.iter().map(|v| v.hidden).sum();
    if cfg.projector_hidden != 4 * fused {
        p.push(format!(
            "projector_hidden {}: prismatic's projector is 4 x the fused vision width ({})",
            cfg.projector_hidden,
            4 * fused
        ));
    }
    if cfg.llm.qkv_bias {
        p.push("llm.qkv_bias = true (Qwen2): OpenVLA-OFT's LLM is Llama-2".to_string());
    }
    if cfg.llm.vocab_size <= PAD_TOKEN_ID
        || cfg.processor.prompt_suffix_token != Some(LLAMA_EMPTY_PIECE)
    {
        p.push(format!(
            "vocab_size {} and prompt_suffix_token {:?}: the reference appends Llama-2's \"▁\" \
             ({LLAMA_EMPTY_PIECE}) to every prompt and pads with <PAD> ({PAD_TOKEN_ID}): it needs \
             the Llama-2 tokenizer",
            cfg.llm.vocab_size, cfg.processor.prompt_suffix_token
        ));
    }
    let head = &cfg.action_head;
    if head.hidden != cfg.llm.hidden || head.blocks != 2 {
        p.push(format!(
            "action head of width {} with {} blocks: L1RegressionActionHead has 2 blocks of the \
             LLM's width ({})",
            head.hidden, head.blocks, cfg.llm.hidden
        ));
    }
    let sizes = (cfg.chunk_len, cfg.action_dim, cfg.proprio_dim);
    let platform = PLATFORMS
        .iter()
        .find(|(_, c, a, s)| (*c, *a, *s) == sizes)
        .map(|(name, ..)| *name);
    if platform.is_none() {
        p.push(format!(
            "(chunk_len, action_dim, proprio_dim) = {sizes:?}: the reference's constants are those \
             of LIBERO (8, 7, 8), ALOHA (25, 14, 14) or BRIDGE (5, 7, 7)"
        ));
    }
    (p, platform)
}

fn write_json(path: &Path, value: &Value) -> Result<()> {
    let text = serde_json::to_string_pretty(value).expect("a JSON value serialises");
    std::fs::write(path, text + "\n").map_err(|e| ModelError::io(path, e))
}

/// `config.json` as `OpenVLAConfig.save_pretrained` writes it for this model.
fn config_json(cfg: &VlaConfig, norm_stats: Value, dtype: DType) -> Value {
    let l = &cfg.llm;
    json!({
        "arch_specifier": "no-align+fused-gelu-mlp",
        "architectures": ["OpenVLAForActionPrediction"],
        "auto_map": {
            "AutoConfig": "configuration_prismatic.OpenVLAConfig",
            "AutoModelForVision2Seq": "modeling_prismatic.OpenVLAForActionPrediction"
        },
        "hf_llm_id": "meta-llama/Llama-2-7b-hf",
        "image_resize_strategy": "resize-naive",
        "image_sizes": [cfg.image_size, cfg.image_size],
        "llm_backbone_id": "llama2-7b-pure",
        "llm_max_length": 2048,
        "model_type": "openvla",
        "n_action_bins": 256,
        "norm_stats": norm_stats,
        "output_projector_states": false,
        "pad_to_multiple_of": 64,
        "pad_token_id": PAD_TOKEN_ID,
        "text_config": {
            "hidden_size": l.hidden,
            "intermediate_size": l.mlp_hidden,
            "model_type": "llama",
            "num_attention_heads": l.heads,
            "num_hidden_layers": l.layers,
            "num_key_value_heads": l.kv_heads,
            "pad_token_id": PAD_TOKEN_ID,
            "rms_norm_eps": l.rms_eps,
            "rope_theta": l.rope_theta,
            "vocab_size": l.vocab_size
        },
        "timm_model_ids": TIMM_IDS.map(|t| t.0),
        "timm_override_act_layers": [null, null],
        "torch_dtype": if dtype == DType::BF16 { "bfloat16" } else { "float32" },
        "transformers_version": "4.40.1",
        "use_fused_vision_backbone": true,
        "vision_backbone_id": "dinosiglip-vit-so-224px"
    })
}

/// `preprocessor_config.json` as `PrismaticImageProcessor.save_pretrained` writes it.
fn preprocessor_json(cfg: &VlaConfig) -> Value {
    let s = cfg.image_size;
    let stats: Vec<_> = cfg.vision.iter().map(|v| pixel_mean_std(v.kind)).collect();
    // The means / stds as timm's data config has them (decimal) and as torchvision's
    // Normalize keeps them (f32 widened).
    let decimal = |v: &[f32; 3]| v.map(|x| x.to_string().parse::<f64>().unwrap_or(x as f64));
    let widened = |v: &[f32; 3]| v.map(f64::from);
    let n = cfg.vision.len();
    json!({
        "image_processor_type": "PrismaticImageProcessor",
        "image_resize_strategy": "resize-naive",
        "input_sizes": vec![[3, s, s]; n],
        "interpolations": vec!["bicubic"; n],
        "means": stats.iter().map(|(m, _)| decimal(m)).collect::<Vec<_>>(),
        "processor_class": "PrismaticProcessor",
        "stds": stats.iter().map(|(_, d)| decimal(d)).collect::<Vec<_>>(),
        "tvf_crop_params": vec![json!({"output_size": [s, s]}); n],
        "tvf_do_letterbox": false,
        "tvf_letterbox_fill": null,
        "tvf_normalize_params": stats.iter().map(|(m, d)| json!({
            "inplace": false, "mean": widened(m), "std": widened(d)
        })).collect::<Vec<_>>(),
        "tvf_resize_params": vec![json!({
            "antialias": true, "interpolation": 3, "max_size": null, "size": [s, s]
        }); n],
        "use_fused_vision_backbone": true
    })
}

/// The Llama tokenizer settings OpenVLA's processor saves, for a source without
/// `tokenizer_config.json` (avavla's layout keeps only `tokenizer.json`).
fn tokenizer_config_json() -> Value {
    json!({
        "add_bos_token": true,
        "add_eos_token": false,
        "bos_token": "<s>",
        "eos_token": "</s>",
        "legacy": true,
        "model_max_length": 2048,
        "pad_token": "<PAD>",
        "padding_side": "right",
        "processor_class": "PrismaticProcessor",
        "tokenizer_class": "LlamaTokenizer",
        "unk_token": "<unk>"
    })
}

/// The merged model's tensors (all but the components), in shards of at most `max` bytes
/// (a tensor larger than that gets a shard of its own), named as `save_pretrained` names them.
fn write_shards(dir: &Path, tensors: &BTreeMap<&str, Tensor>, max: u64) -> Result<usize> {
    let mut shards: Vec<Vec<(&str, &Tensor)>> = vec![Vec::new()];
    let mut size = 0u64;
    for (name, t) in tensors {
        let bytes = (t.elem_count() * t.dtype().size_in_bytes()) as u64;
        if size > 0 && size + bytes > max {
            shards.push(Vec::new());
            size = 0;
        }
        size += bytes;
        shards
            .last_mut()
            .expect("one shard at least")
            .push((name, t));
    }
    let n = shards.len();
    let metadata = Some(HashMap::from([("format".to_string(), "pt".to_string())]));
    let mut weight_map = BTreeMap::new();
    for (i, shard) in shards.iter().enumerate() {
        let file = if n == 1 {
            WEIGHTS_FILE.to_string()
        } else {
            format!("model-{:05}-of-{n:05}.safetensors", i + 1)
        };
        let path = dir.join(&file);
        safetensors::serialize_to_file(shard.iter().copied(), metadata.clone(), &path)
            .map_err(|e| error(dir, format!("{file}: {e}")))?;
        weight_map.extend(
            shard
                .iter()
                .map(|(name, _)| (name.to_string(), file.clone())),
        );
    }
    if n > 1 {
        let total: usize = tensors
            .values()
            .map(|t| t.elem_count() * t.dtype().size_in_bytes())
            .sum();
        let index = json!({"metadata": {"total_size": total}, "weight_map": weight_map});
        write_json(&dir.join(INDEX_FILE), &index)?;
    }
    Ok(n)
}

/// The source's `tokenizer.json` (both layouts hold the one the source was read with), its
/// BPE merges written as `"a b"` strings: tokenizers 0.20+ (avavla's, when it saves a
/// checkpoint) writes them as `["a", "b"]` pairs, which the tokenizers 0.19 the reference
/// pins cannot read ("data did not match any variant of untagged enum ModelWrapper").
fn write_tokenizer_json(src: &Path, dst: &Path) -> Result<()> {
    let path = src.join(TOKENIZER_FILE);
    let text = std::fs::read_to_string(&path).map_err(|e| ModelError::io(&path, e))?;
    let mut tok: Value =
        serde_json::from_str(&text).map_err(|e| error(src, format!("{TOKENIZER_FILE}: {e}")))?;
    if let Some(merges) = tok
        .pointer_mut("/model/merges")
        .and_then(Value::as_array_mut)
    {
        for m in merges.iter_mut() {
            let Some(pair) = m.as_array() else { continue };
            let pieces: Vec<&str> = pair.iter().filter_map(Value::as_str).collect();
            let [a, b] = pieces.as_slice() else {
                return Err(error(
                    src,
                    format!("{TOKENIZER_FILE}: merge {m} is not a pair of strings"),
                ));
            };
            if a.contains(' ') || b.contains(' ') {
                return Err(error(
                    src,
                    format!(
                        "{TOKENIZER_FILE}: merge {m} has a piece with a space, which the \
                         reference's tokenizers 0.19 cannot express"
                    ),
                ));
            }
            *m = Value::String(format!("{a} {b}"));
        }
    }
    write_json(&dst.join(TOKENIZER_FILE), &tok)
}

/// Copies `name` from `src` to `dst` when `src` has it; whether it did.
fn copy_if_present(src: &Path, dst: &Path, name: &str) -> Result<bool> {
    let from = src.join(name);
    if !from.is_file() {
        return Ok(false);
    }
    std::fs::copy(&from, dst.join(name)).map_err(|e| ModelError::io(&from, e))?;
    Ok(true)
}

/// Name and shape of every tensor the reference builds but avavla's model never runs: the
/// last block of each ViT (features come from the one before; same shapes as block 0),
/// the ViTs' final norms, SigLIP's attention-pool head and `lm_head`.
fn unused_shapes(cfg: &VlaConfig, tensors: &HashMap<String, Tensor>) -> Vec<(String, Vec<usize>)> {
    let mut out = Vec::new();
    for (v, prefix) in cfg.vision.iter().zip(BRANCH_PREFIXES) {
        let first = format!("{prefix}.blocks.0.");
        let last = format!("{prefix}.blocks.{}.", v.layers - 1);
        for (name, t) in tensors {
            if let Some(rest) = name.strip_prefix(&first) {
                out.push((format!("{last}{rest}"), t.dims().to_vec()));
            }
        }
        let (d, m) = (v.hidden, v.mlp_hidden);
        out.push((format!("{prefix}.norm.weight"), vec![d]));
        out.push((format!("{prefix}.norm.bias"), vec![d]));
        if v.kind == VitKind::Siglip {
            let pool: [(&str, &[usize]); 13] = [
                ("latent", &[1, 1, d]),
                ("q.weight", &[d, d]),
                ("q.bias", &[d]),
                ("kv.weight", &[2 * d, d]),
                ("kv.bias", &[2 * d]),
                ("proj.weight", &[d, d]),
                ("proj.bias", &[d]),
                ("norm.weight", &[d]),
                ("norm.bias", &[d]),
                ("mlp.fc1.weight", &[m, d]),
                ("mlp.fc1.bias", &[m]),
                ("mlp.fc2.weight", &[d, m]),
                ("mlp.fc2.bias", &[d]),
            ];
            out.extend(
                pool.iter()
                    .map(|(n, s)| (format!("{prefix}.attn_pool.{n}"), s.to_vec())),
            );
        }
    }
    out.push((
        "language_model.lm_head.weight".to_string(),
        vec![cfg.llm.vocab_size, cfg.llm.hidden],
    ));
    out
}

/// Adds zeros for the [`unused_shapes`] the source lacks (a checkpoint trained here keeps
/// none of them: the trainer drops what the model does not run), so that the reference
/// finds every tensor it builds and this loader counts the ViT blocks right; the names
/// added, sorted. The values never reach an action.
fn fill_unused(cfg: &VlaConfig, tensors: &mut HashMap<String, Tensor>) -> Result<Vec<String>> {
    let mut added = Vec::new();
    for (name, shape) in unused_shapes(cfg, tensors) {
        if !tensors.contains_key(&name) {
            tensors.insert(
                name.clone(),
                Tensor::zeros(shape, DType::F32, &Device::Cpu)?,
            );
            added.push(name);
        }
    }
    added.sort();
    Ok(added)
}

/// The merged model's tensors, and each component's (keys as DDP saves them: `module.` +
/// the name inside the component), in the dtypes they are written in.
/// The AVA release's generator file, when the model has AVA, comes last.
type Split<'a> = (BTreeMap<&'a str, Tensor>, Vec<Vec<(String, Tensor)>>);

fn split(tensors: &HashMap<String, Tensor>, dtype: DType) -> Result<Split<'_>> {
    let mut merged = BTreeMap::new();
    let mut components: Vec<Vec<(String, Tensor)>> = vec![Vec::new(); COMPONENTS.len() + 1];
    for (name, t) in tensors {
        if let Some(key) = generator::release_key(name) {
            components[COMPONENTS.len()].push((format!("module.{key}"), t.to_dtype(dtype)?));
            continue;
        }
        let Some(i) = COMPONENTS
            .iter()
            .position(|(_, prefix)| name.starts_with(&format!("{prefix}.")))
        else {
            merged.insert(name.as_str(), t.to_dtype(dtype)?);
            continue;
        };
        let (stem, prefix) = COMPONENTS[i];
        // finetune.py keeps the proprio projector in f32 (only the action head is made bf16,
        // by `init_module(..., to_bf16=True)`).
        let dtype = if stem == PROPRIO_PROJECTOR {
            DType::F32
        } else {
            dtype
        };
        let key = &name[prefix.len() + 1..];
        components[i].push((format!("module.{key}"), t.to_dtype(dtype)?));
    }
    for c in &mut components {
        c.sort_by(|a, b| a.0.cmp(&b.0));
    }
    Ok((merged, components))
}

/// Exports the checkpoint in `src` (avavla's layout or OpenVLA-OFT's) to `out`, atomically
/// (a temporary sibling renamed into place; an existing `out` is replaced).
pub fn export(src: &Path, out: &Path, opts: &ExportOptions) -> Result<ExportReport> {
    if !matches!(opts.dtype, DType::F32 | DType::BF16) {
        return Err(ModelError::Unsupported(format!(
            "export dtype {:?}: f32 or bf16",
            opts.dtype
        )));
    }
    if let (Ok(a), Ok(b)) = (src.canonicalize(), out.canonicalize()) {
        if a == b {
            return Err(error(
                src,
                "export would replace its own source: choose another --out",
            ));
        }
    }
    let source = read_source(src, opts.step)?;
    let (problems, platform) = reference_problems(&source.cfg);
    let Some(platform) = platform.filter(|_| problems.is_empty()) else {
        return Err(ModelError::Unsupported(format!(
            "{}: the OpenVLA-OFT reference cannot rebuild this model:\n  {}",
            src.display(),
            problems.join("\n  ")
        )));
    };
    let step = source.step;
    let mut tensors = source.tensors;
    let zero_filled = fill_unused(&source.cfg, &mut tensors)?;
    let (merged, components) = split(&tensors, opts.dtype)?;
    let norm_stats = match std::fs::read_to_string(src.join(STATISTICS_FILE)) {
        Ok(text) => serde_json::from_str(&text)
            .map_err(|e| error(src, format!("{STATISTICS_FILE}: {e}")))?,
        Err(_) => json!({}),
    };
    let mut missing = Vec::new();
    let mut shards = 0;
    avavla_fs::write_dir(out, |dir| -> Result<()> {
        write_json(
            &dir.join(CONFIG_JSON),
            &config_json(&source.cfg, norm_stats, opts.dtype),
        )?;
        write_json(
            &dir.join(PREPROCESSOR_JSON),
            &preprocessor_json(&source.cfg),
        )?;
        shards = write_shards(dir, &merged, opts.max_shard_bytes)?;
        let stems = COMPONENTS.iter().map(|(stem, _)| *stem);
        for (stem, mut tensors) in stems.chain([generator::STEM]).zip(components) {
            if stem == generator::STEM {
                if !source.cfg.use_ava {
                    continue;
                }
                let buffers = generator::buffers(&source.cfg)?;
                tensors.extend(buffers.into_iter().map(|(k, t)| (format!("module.{k}"), t)));
            }
            let path = dir.join(component_file(stem, step));
            super::pickle::write_state_dict(&path, &tensors)?;
        }
        write_tokenizer_json(src, dir)?;
        for name in TOKENIZER_EXTRAS {
            if !copy_if_present(src, dir, name)? && name == TOKENIZER_EXTRAS[0] {
                write_json(&dir.join(name), &tokenizer_config_json())?;
            }
        }
        if !copy_if_present(src, dir, STATISTICS_FILE)? {
            missing.push(STATISTICS_FILE.to_string());
        }
        Ok(())
    })?;
    Ok(ExportReport {
        step,
        shards,
        tensors: tensors.len(),
        platform,
        missing,
        zero_filled,
        ava: source.cfg.use_ava.then(|| source.cfg.ava.clone()),
    })
}
