//! The AVA-VLA release's extra component file, `vision_attn_weight_generator--{step}_checkpoint.pt`:
//! the state dict of its `AttentionWeightGenerator`, which is avavla's AVA module
//! ([`crate::ava`], parameters under `ava.` with the release's names) plus B, the
//! recurrent-state MLP (the release's `action2embed_input`, avavla's `recurrent_state_mlp`).
//!
//! The file also holds the release's persistent buffers, which are no parameters: the
//! rotary tables `cos_cache` / `sin_cache` of both attentions (`max_position` 1024 + 128
//! rows), the cross-attention's `query_position_ids` / `key_position_ids` and, with two or
//! more images, the self-attention's `position_ids`. The loader checks them against what
//! avavla computes and takes the key positions' offset from them; the export writes them.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};

use crate::ava::release_rope_angle;
use crate::config::VlaConfig;
use crate::error::{ModelError, Result};
use crate::vla::{AVA_PREFIX, STATE_MLP_PREFIX};

pub const STEM: &str = "vision_attn_weight_generator";
/// B's name in the release's module.
const STATE_MLP_KEY: &str = "action2embed_input";
const QUERY_IDS: &str = "block.inject_action.query_position_ids";
const KEY_IDS: &str = "block.inject_action.key_position_ids";
const SELF_IDS: &str = "block.self_attn.position_ids";
const ATTENTIONS: [&str; 2] = [
    "block.inject_action.cross_attn",
    "block.self_attn.self_attn",
];
/// Rows of the release's rotary tables: `MultiheadAttention(max_position=1024)` + 128.
pub const ROPE_ROWS: usize = 1024 + 128;
/// The release's attention head width (`num_heads = embed_dim // 128`).
pub const HEAD_DIM: usize = 128;

/// Whether `key` (DDP prefix removed) is one of the release's buffers.
pub fn is_buffer(key: &str) -> bool {
    [QUERY_IDS, KEY_IDS, SELF_IDS].contains(&key)
        || ATTENTIONS.iter().any(|a| {
            [format!("{a}.cos_cache"), format!("{a}.sin_cache")]
                .iter()
                .any(|b| b == key)
        })
}

/// avavla's parameter name for the release's `key` (not a buffer).
pub fn param_name(key: &str) -> String {
    match key.strip_prefix(STATE_MLP_KEY) {
        Some(rest) if rest.starts_with('.') => format!("{STATE_MLP_PREFIX}{rest}"),
        _ => format!("{AVA_PREFIX}.{key}"),
    }
}

/// The release's key for avavla parameter `name`, if it belongs in the generator file.
pub fn release_key(name: &str) -> Option<String> {
    if let Some(rest) = name.strip_prefix(STATE_MLP_PREFIX) {
        return rest
            .starts_with('.')
            .then(|| format!("{STATE_MLP_KEY}{rest}"));
    }
    let rest = name.strip_prefix(AVA_PREFIX)?.strip_prefix('.')?;
    Some(rest.to_string())
}

fn error(path: &Path, message: String) -> ModelError {
    ModelError::Checkpoint {
        dir: path.to_path_buf(),
        message,
    }
}

fn ids(start: usize, len: usize) -> Vec<i64> {
    (start as i64..(start + len) as i64).collect()
}

/// The release's rotary table of one attention: (ROPE_ROWS, head_dim), the cos or sin of
/// [`release_rope_angle`] at row p, column c.
fn rope_table(theta: f64, sin: bool) -> Vec<f32> {
    (0..ROPE_ROWS)
        .flat_map(|p| {
            (0..HEAD_DIM).map(move |c| {
                let a = release_rope_angle(p, c, HEAD_DIM, theta);
                if sin {
                    a.sin()
                } else {
                    a.cos()
                }
            })
        })
        .collect()
}

/// The buffers the release's module holds for `cfg` (what `load_state_dict` expects).
pub fn buffers(cfg: &VlaConfig) -> Result<Vec<(String, Tensor)>> {
    let (l_i, l_a, a) = (cfg.visual_tokens(), cfg.action_tokens(), &cfg.ava);
    let dev = &Device::Cpu;
    let long = |v: Vec<i64>| Tensor::from_vec(v.clone(), v.len(), dev);
    let mut out = vec![
        (QUERY_IDS.to_string(), long(ids(0, l_i))?),
        (
            KEY_IDS.to_string(),
            long(ids(l_i + a.key_position_offset, l_a))?,
        ),
    ];
    if cfg.cameras.len() > 1 {
        out.push((SELF_IDS.to_string(), long(ids(0, l_i))?));
    }
    for attn in ATTENTIONS {
        for (name, sin) in [("cos_cache", false), ("sin_cache", true)] {
            let t = Tensor::from_vec(rope_table(a.rope_theta, sin), (ROPE_ROWS, HEAD_DIM), dev)?;
            out.push((format!("{attn}.{name}"), t));
        }
    }
    Ok(out)
}

/// What the release's buffers in `path` say about the model: the offset of the key
/// positions after the image positions. Each buffer must be the one the release builds for
/// `visual_tokens` image tokens, `action_tokens` state tokens and `cameras` images, with
/// rotary tables of `theta` (checked to 1e-2, which bf16 storage passes and any other
/// layout or base fails); avavla computes its own tables from the same formula.
pub fn key_position_offset(
    path: &Path,
    buffers: &HashMap<String, Tensor>,
    (visual_tokens, action_tokens, cameras): (usize, usize, usize),
    theta: f64,
) -> Result<usize> {
    let get = |key: &str| -> Result<Vec<f64>> {
        let t = buffers
            .get(key)
            .ok_or_else(|| error(path, format!("no buffer {key}")))?;
        Ok(t.flatten_all()?.to_dtype(DType::F64)?.to_vec1::<f64>()?)
    };
    let expect_ids = |key: &str, want: Vec<i64>| -> Result<()> {
        let got = get(key)?;
        if got.iter().map(|&v| v as i64).ne(want.iter().copied()) {
            return Err(error(
                path,
                format!(
                    "buffer {key}: expected positions {}..{} ({} of them), found {} values starting {:?}",
                    want[0],
                    want[want.len() - 1],
                    want.len(),
                    got.len(),
                    got.first()
                ),
            ));
        }
        Ok(())
    };
    expect_ids(QUERY_IDS, ids(0, visual_tokens))?;
    let first_key = get(KEY_IDS)?.first().copied().unwrap_or(0.0) as i64;
    let offset = usize::try_from(first_key - visual_tokens as i64).map_err(|_| {
        error(
            path,
            format!("buffer {KEY_IDS}: starts at {first_key}, before the {visual_tokens} image positions"),
        )
    })?;
    expect_ids(KEY_IDS, ids(visual_tokens + offset, action_tokens))?;
    match (cameras > 1, buffers.contains_key(SELF_IDS)) {
        (true, _) => expect_ids(SELF_IDS, ids(0, visual_tokens))?,
        (false, true) => {
            return Err(error(
                path,
                format!("buffer {SELF_IDS}: the release has it only for two or more images, the model has one"),
            ))
        }
        (false, false) => {}
    }
    for attn in ATTENTIONS {
        for (name, sin) in [("cos_cache", false), ("sin_cache", true)] {
            let key = format!("{attn}.{name}");
            let got = get(&key)?;
            let want = rope_table(theta, sin);
            let worst = got
                .iter()
                .zip(&want)
                .map(|(g, &w)| (g - w as f64).abs())
                .fold(0.0, f64::max);
            if got.len() != want.len() || worst > 1e-2 {
                return Err(error(
                    path,
                    format!(
                        "buffer {key}: not the release's rotary table ({ROPE_ROWS} x {HEAD_DIM}, theta {theta}): {} values, max difference {worst:.3}",
                        got.len()
                    ),
                ));
            }
        }
    }
    Ok(offset)
}
