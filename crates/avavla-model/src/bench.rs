//! `avavla bench`: parameters, sequence length, FLOPs, latency and achieved throughput of
//! the policy step, for several prune ratios with AVA on, and for the OFT baseline (AVA
//! and state-init off), next to a plain f32 GEMM as this machine's practical peak.
//!
//! FLOPs are those of the matrix products actually run (counted by `ops::matmul` from the
//! operand shapes), so pruned rows report the work they really did. Models are randomly
//! initialised: latency does not depend on the weights' values.

use std::time::Instant;

use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use serde::Serialize;

use crate::checkpoint::parameter_shapes;
use crate::config::VlaConfig;
use crate::error::Result;
use crate::ops;
use crate::policy::{CameraImage, EpisodeState, Observation, StepOptions, VlaModel};
use crate::tokenizer::PromptTokenizer;

pub const PRUNE_RATIOS: [f64; 4] = [0.0, 0.5, 0.7, 0.9];

#[derive(Debug, Clone, Serialize)]
pub struct BenchRow {
    /// Episodes stepped together (the server's dynamic batch).
    pub batch: usize,
    pub ava: bool,
    pub prune_ratio: f64,
    pub seq_len: usize,
    pub gflops_per_step: f64,
    pub step_ms_median: f64,
    pub achieved_gflops: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub preset: String,
    pub params: usize,
    pub gemm_peak_gflops: f64,
    /// Whether the models kept their linear weights packed for the inference product
    /// (`ops::kernels::PackedWeight`: AVX2 + FMA without AVX-512).
    pub packed_weights: bool,
    pub rows: Vec<BenchRow>,
}

#[derive(Debug, Clone)]
pub struct BenchOptions {
    /// Timed steps per row (after one warm-up step).
    pub iters: usize,
    /// Episodes stepped together per row (1: one policy step; more: a serving batch).
    pub batch: usize,
    /// Where the models and the GEMM run.
    pub device: Device,
}

fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(f64::total_cmp);
    xs[xs.len() / 2]
}

/// A fixed random observation for `cfg`.
pub fn random_observation(cfg: &VlaConfig, seed: u64) -> Observation {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let s = cfg.image_size;
    Observation {
        images: cfg
            .cameras
            .iter()
            .map(|_| CameraImage {
                width: s,
                height: s,
                channels: 3,
                pixels: (0..s * s * 3).map(|_| rng.random()).collect(),
            })
            .collect(),
        proprio: (0..cfg.proprio_dim)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect(),
        instruction: "put the red block in the blue bowl".to_string(),
    }
}

/// GFLOP/s of a plain (m x k) @ (k x n) f32 product, median of `iters`.
pub fn gemm_gflops(m: usize, k: usize, n: usize, iters: usize, dev: &Device) -> Result<f64> {
    let a = Tensor::randn(0f32, 1.0, (m, k), dev)?;
    let b = Tensor::randn(0f32, 1.0, (k, n), dev)?;
    a.matmul(&b)?;
    let times = (0..iters.max(3))
        .map(|_| {
            let t = Instant::now();
            a.matmul(&b).map(|_| t.elapsed().as_secs_f64())
        })
        .collect::<candle_core::Result<Vec<_>>>()?;
    Ok(2.0 * (m * k * n) as f64 / median(times) / 1e9)
}

/// Median latency and FLOPs of one policy step of `model` on the episodes of `obs` (one
/// each, stepped together) at `ratio`, after one warm-up step.
pub fn measure_step(
    model: &VlaModel,
    obs: &[Observation],
    ratio: f64,
    iters: usize,
) -> Result<BenchRow> {
    let opts = StepOptions { prune_ratio: ratio };
    let mut state = vec![EpisodeState::default(); obs.len()];
    // Warm-up; it also moves the recurrent state off zero as in a running episode.
    model.step_batch(obs, &mut state, &opts)?;
    let mut times = Vec::with_capacity(iters);
    let mut flops = 0;
    let mut seq_len = 0;
    for _ in 0..iters.max(1) {
        let f0 = ops::flops_so_far();
        let t = Instant::now();
        let out = model.step_batch(obs, &mut state, &opts)?;
        times.push(t.elapsed().as_secs_f64());
        flops = ops::flops_so_far() - f0;
        seq_len = out[0].seq_len;
    }
    let ms = median(times) * 1e3;
    let gflops = flops as f64 / 1e9;
    Ok(BenchRow {
        batch: obs.len(),
        ava: model.config().use_ava,
        prune_ratio: ratio,
        seq_len,
        gflops_per_step: gflops,
        step_ms_median: ms,
        achieved_gflops: gflops / (ms / 1e3),
    })
}

/// Runs the benchmark for `cfg` (whose `use_ava` / `state_init` are overridden per row);
/// `on_row` sees each row as soon as it is measured.
pub fn run(
    cfg: &VlaConfig,
    tokenizer: &PromptTokenizer,
    opts: BenchOptions,
    mut on_row: impl FnMut(&BenchRow),
) -> Result<BenchReport> {
    let dev = &opts.device;
    let mut full = cfg.clone();
    full.use_ava = true;
    full.state_init = true;
    let params = parameter_shapes(&full)?
        .iter()
        .map(|(_, s)| s.iter().product::<usize>())
        .sum();
    let obs: Vec<Observation> = (0..opts.batch.max(1) as u64)
        .map(|seed| random_observation(cfg, seed))
        .collect();
    let mut rows = Vec::new();
    let mut seq_len = 0;
    for (ava, ratios) in [(true, &PRUNE_RATIOS[..]), (false, &PRUNE_RATIOS[..1])] {
        let mut variant = full.clone();
        variant.use_ava = ava;
        variant.state_init = ava;
        let model = VlaModel::random(&variant, tokenizer.clone(), 0, dev)?;
        for &ratio in ratios {
            let row = measure_step(&model, &obs, ratio, opts.iters)?;
            seq_len = seq_len.max(row.seq_len);
            on_row(&row);
            rows.push(row);
        }
    }
    let gemm_peak_gflops = gemm_gflops(
        seq_len.max(256),
        cfg.llm.hidden,
        cfg.llm.mlp_hidden,
        10,
        dev,
    )?;
    Ok(BenchReport {
        preset: cfg.name.clone(),
        params,
        gemm_peak_gflops,
        packed_weights: ops::kernels::packs_weights() && dev.is_cpu(),
        rows,
    })
}
