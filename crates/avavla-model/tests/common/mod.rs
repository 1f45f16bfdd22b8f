//! Shared fixtures: a tiny model built in memory and random observations.

use std::sync::Arc;

use avavla_model::vla::{ForwardOptions, Pruning};
use avavla_model::{Observation, PromptTokenizer, VlaConfig, VlaModel};
use candle_core::{Device, Tensor};

pub const WORDS: &str = "put pick place press open close the a red green blue yellow block bowl plate button cup drawer in on into of";

pub fn tiny_config(use_ava: bool, state_init: bool) -> VlaConfig {
    let mut cfg = VlaConfig::preset("tiny").unwrap();
    cfg.use_ava = use_ava;
    cfg.state_init = state_init;
    cfg
}

pub fn tokenizer() -> PromptTokenizer {
    PromptTokenizer::word_level(WORDS.split(' ')).unwrap()
}

/// A randomly initialised inference model (plain tensors, fused kernels).
pub fn build(cfg: &VlaConfig, seed: u64) -> Arc<VlaModel> {
    Arc::new(VlaModel::random(cfg, tokenizer(), seed, &Device::Cpu).unwrap())
}

/// A random observation (see `bench::random_observation`) with `instruction`.
pub fn observation(cfg: &VlaConfig, seed: u64, instruction: &str) -> Observation {
    let mut obs = avavla_model::bench::random_observation(cfg, seed);
    obs.instruction = instruction.to_string();
    obs
}

/// The forward options of the tests: tau 0.5, `pruning`, no extra read-outs, AVA on.
pub fn forward_options(pruning: Pruning) -> ForwardOptions {
    ForwardOptions {
        tau: 0.5,
        pruning,
        visual_hidden: false,
        visual_attention: false,
        omega_off: false,
    }
}

/// Largest |a - b| over two tensors of one shape.
pub fn max_tensor_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar()
        .unwrap()
}

pub fn max_abs_diff(a: &[Vec<f32>], b: &[Vec<f32>]) -> f32 {
    a.iter()
        .flatten()
        .zip(b.iter().flatten())
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}
