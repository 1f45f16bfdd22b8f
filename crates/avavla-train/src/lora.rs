//! LoRA without touching the model code: which weights are adapted, the adapter maths, the
//! adapter config file, and the merged tensors ([`crate::checkpoint::merge`] writes them).
//!
//! An adapted linear weight `X.weight` (out x in) gets two trainable matrices,
//! `X.lora_A.weight` (rank x in, uniform in +-1/sqrt(in), PEFT's default) and
//! `X.lora_B.weight` (out x rank, zeros, so training starts from the base model), and the
//! model sees W' = W + (alpha / rank) lora_B lora_A. The parameter store
//! ([`crate::params`]) hands W' to the model constructors as a graph node, so the gradient
//! reaches both adapter matrices.
//!
//! Adapted: in the LLM (`llm` group) every decoder layer's q/k/v/o and gate/up/down
//! projections; in the vision backbone (`vision` group) every ViT block's `attn.qkv`,
//! `attn.proj`, `mlp.fc1`, `mlp.fc2`. The other parameters of an adapted group (norms,
//! embeddings, biases, patch embedding, positions) are frozen.
//!
//! Checkpoint layout of a LoRA run: `model.safetensors` holds the base weights under their
//! model names plus the adapters under the `lora_A` / `lora_B` names, and
//! `adapter_config.json` gives `r` (PEFT's key for the rank), `lora_alpha` and the groups. Because of the adapter
//! tensors, `VlaModel::load` refuses such a directory (unexpected tensors) instead of
//! silently loading the base model; [`crate::checkpoint::merge`] turns it into a plain
//! checkpoint.

use std::collections::HashMap;
use std::path::Path;

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use crate::config::{LoraConfig, LoraGroup};
use crate::error::{Result, TrainError};

pub const ADAPTER_CONFIG_FILE: &str = "adapter_config.json";
const A_SUFFIX: &str = ".lora_A.weight";
const B_SUFFIX: &str = ".lora_B.weight";

const LLM_PREFIX: &str = "language_model.";
const VISION_PREFIX: &str = "vision_backbone.";
const LLM_TARGETS: [&str; 7] = [
    ".self_attn.q_proj.weight",
    ".self_attn.k_proj.weight",
    ".self_attn.v_proj.weight",
    ".self_attn.o_proj.weight",
    ".mlp.gate_proj.weight",
    ".mlp.up_proj.weight",
    ".mlp.down_proj.weight",
];
const VISION_TARGETS: [&str; 4] = [
    ".attn.qkv.weight",
    ".attn.proj.weight",
    ".mlp.fc1.weight",
    ".mlp.fc2.weight",
];

/// The LoRA group a parameter belongs to, if any.
pub fn group_of(name: &str) -> Option<LoraGroup> {
    if name.starts_with(LLM_PREFIX) {
        Some(LoraGroup::Llm)
    } else if name.starts_with(VISION_PREFIX) {
        Some(LoraGroup::Vision)
    } else {
        None
    }
}

/// Whether `name` is a linear weight that LoRA adapts (when its group is enabled).
pub fn is_target(name: &str) -> bool {
    match group_of(name) {
        Some(LoraGroup::Llm) => {
            name.starts_with("language_model.model.layers.")
                && LLM_TARGETS.iter().any(|t| name.ends_with(t))
        }
        Some(LoraGroup::Vision) => {
            name.contains(".blocks.") && VISION_TARGETS.iter().any(|t| name.ends_with(t))
        }
        None => false,
    }
}

/// Names of the lora_A and lora_B matrices of the adapted weight `weight` (`X.weight`).
pub fn adapter_names(weight: &str) -> (String, String) {
    let module = weight.strip_suffix(".weight").unwrap_or(weight);
    (format!("{module}{A_SUFFIX}"), format!("{module}{B_SUFFIX}"))
}

/// W' = W + scale * lora_B lora_A. The one place the adapted weight is computed: training, the
/// unmerged model and [`crate::checkpoint::merge`] all call it, so merged weights are bit-identical to the
/// ones the LoRA model ran with.
pub fn adapted_weight(
    w: &Tensor,
    lora_a: &Tensor,
    lora_b: &Tensor,
    scale: f64,
) -> candle_core::Result<Tensor> {
    w + (avavla_model::ops::matmul(lora_b, lora_a)? * scale)?
}

/// `adapter_config.json` (PEFT's key names for rank and alpha).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AdapterConfig {
    #[serde(rename = "r")]
    pub rank: usize,
    pub lora_alpha: f64,
    pub groups: Vec<LoraGroup>,
}

impl AdapterConfig {
    pub fn from_lora(cfg: &LoraConfig) -> Self {
        AdapterConfig {
            rank: cfg.rank,
            lora_alpha: cfg.alpha,
            groups: cfg.groups.clone(),
        }
    }

    /// alpha / rank, the factor on lora_B lora_A.
    pub fn scale(&self) -> f64 {
        self.lora_alpha / self.rank as f64
    }

    pub fn save(&self, dir: &Path) -> Result<()> {
        let path = dir.join(ADAPTER_CONFIG_FILE);
        let text = serde_json::to_string_pretty(self).expect("AdapterConfig serialises");
        std::fs::write(&path, text).map_err(|e| TrainError::io(&path, e))
    }

    /// The adapter config of a checkpoint directory, `None` when it has none.
    pub fn load(dir: &Path) -> Result<Option<Self>> {
        let path = dir.join(ADAPTER_CONFIG_FILE);
        if !path.exists() {
            return Ok(None);
        }
        let cfg: AdapterConfig = avavla_fs::read_json(&path)?;
        if cfg.rank == 0 {
            return Err(TrainError::checkpoint(&path, "r must be at least 1"));
        }
        Ok(Some(cfg))
    }
}

/// Replaces every adapter pair in `tensors` by its merged weight; returns the model's
/// parameters only. `origin` names the checkpoint in errors.
pub fn merge_tensors(
    mut tensors: HashMap<String, Tensor>,
    scale: f64,
    origin: &Path,
) -> Result<HashMap<String, Tensor>> {
    let a_names: Vec<String> = tensors
        .keys()
        .filter(|k| k.ends_with(A_SUFFIX))
        .cloned()
        .collect();
    for a_name in a_names {
        let module = &a_name[..a_name.len() - A_SUFFIX.len()];
        let weight = format!("{module}.weight");
        let b_name = format!("{module}{B_SUFFIX}");
        let missing = |what: &str| {
            TrainError::checkpoint(origin, format!("adapter {a_name}: {what} is missing"))
        };
        let a = tensors.remove(&a_name).expect("listed above");
        let b = tensors.remove(&b_name).ok_or_else(|| missing(&b_name))?;
        let w = tensors.get(&weight).ok_or_else(|| missing(&weight))?;
        let merged = adapted_weight(w, &a, &b, scale)?;
        tensors.insert(weight, merged);
    }
    if let Some(orphan) = tensors.keys().find(|k| k.ends_with(B_SUFFIX)) {
        return Err(TrainError::checkpoint(
            origin,
            format!("{orphan} has no matching lora_A"),
        ));
    }
    Ok(tensors)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn targets_are_the_linear_weights_of_the_two_groups() {
        let adapted = [
            "language_model.model.layers.3.self_attn.q_proj.weight",
            "language_model.model.layers.0.mlp.down_proj.weight",
            "vision_backbone.featurizer.blocks.1.attn.qkv.weight",
            "vision_backbone.fused_featurizer.blocks.0.mlp.fc2.weight",
        ];
        let not_adapted = [
            "language_model.model.layers.0.self_attn.q_proj.bias",
            "language_model.model.embed_tokens.weight",
            "language_model.model.layers.0.input_layernorm.weight",
            "vision_backbone.featurizer.patch_embed.proj.weight",
            "projector.fc1.weight",
            "ava.block.inject_action.cross_attn.q_proj.weight",
        ];
        for name in adapted {
            assert!(is_target(name), "{name}");
        }
        for name in not_adapted {
            assert!(!is_target(name), "{name}");
        }
        assert_eq!(
            adapter_names("projector.fc1.weight"),
            (
                "projector.fc1.lora_A.weight".to_string(),
                "projector.fc1.lora_B.weight".to_string()
            )
        );
    }
}
