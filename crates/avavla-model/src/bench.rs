//! `avavla bench`: parameters, sequence length, FLOPs, latency and achieved throughput of
//! the policy step, for several prune ratios with AVA on, and for the OFT baseline (AVA
//! and state-init off), next to a plain GEMM in the models' dtype as this machine's
//! practical peak.
//!
//! FLOPs are those of the matrix products actually run (counted by `ops::matmul` from the
//! operand shapes), so pruned rows report the work they really did. Models are randomly
//! initialised: latency does not depend on the weights' values.
//!
//! The rows take turns, one step each per round, so that they share the machine's drift
//! (a shared VM's speed moves by tens of percent from one minute to the next): their
//! ratios, AVA over OFT among them, compare like for like.

use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use rand::{Rng, SeedableRng};
use serde::Serialize;

use crate::checkpoint::parameter_shapes;
use crate::config::VlaConfig;
use crate::error::Result;
use crate::ops;
use crate::policy::{EpisodeState, Observation, StepOptions, VlaModel};
use crate::tokenizer::PromptTokenizer;
use crate::vla::{PruneRule, Pruning};
use avavla_data::RgbImage;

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
    /// The floating-point type of the models and of the GEMM (`f32`, `bf16`, `f16`).
    pub dtype: String,
    pub gemm_peak_gflops: f64,
    /// Whether the models kept their linear weights packed for the inference product
    /// (`ops::kernels::PackedWeight`: AVX2 + FMA without AVX-512).
    pub packed_weights: bool,
    /// The unpruned AVA step's time over the OFT step's: the median of the rounds' ratios.
    pub ava_over_oft: f64,
    pub rows: Vec<BenchRow>,
    /// The CPU it ran on: the GEMM's speed and its sums' order are the host's.
    pub host: crate::host::Host,
}

#[derive(Debug, Clone)]
pub struct BenchOptions {
    /// Timed steps per row (after one warm-up step).
    pub iters: usize,
    /// Episodes stepped together per row (1: one policy step; more: a serving batch).
    pub batch: usize,
    /// Where the models and the GEMM run.
    pub device: Device,
    /// The floating-point type they run in.
    pub dtype: DType,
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
            .map(|_| RgbImage {
                width: s,
                height: s,
                data: (0..s * s * 3).map(|_| rng.random()).collect(),
            })
            .collect(),
        proprio: (0..cfg.proprio_dim)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect(),
        instruction: "put the red block in the blue bowl".to_string(),
    }
}

/// GFLOP/s of a plain (m x k) @ (k x n) product in `dtype`, median of `iters` (each timed
/// to the device's end of the product: a GPU runs it asynchronously).
pub fn gemm_gflops(
    (m, k, n): (usize, usize, usize),
    iters: usize,
    dev: &Device,
    dtype: DType,
) -> Result<f64> {
    let a = Tensor::randn(0f32, 1.0, (m, k), dev)?.to_dtype(dtype)?;
    let b = Tensor::randn(0f32, 1.0, (k, n), dev)?.to_dtype(dtype)?;
    ops::product(&a, &b)?;
    dev.synchronize()?;
    let times = (0..iters.max(3))
        .map(|_| {
            let t = Instant::now();
            ops::product(&a, &b)?;
            dev.synchronize().map(|_| t.elapsed().as_secs_f64())
        })
        .collect::<candle_core::Result<Vec<_>>>()?;
    Ok(2.0 * (m * k * n) as f64 / median(times) / 1e9)
}

/// One row's timing: a model stepping its episodes (one each, stepped together) at one
/// prune ratio, the recurrent state carried from step to step.
struct StepTimer<'a> {
    model: &'a VlaModel,
    obs: &'a [Observation],
    opts: StepOptions,
    state: Vec<EpisodeState>,
    times: Vec<f64>,
    flops: u64,
    seq_len: usize,
}

impl<'a> StepTimer<'a> {
    /// After one warm-up step, which also moves the state off zero as in a running episode.
    fn new(model: &'a VlaModel, obs: &'a [Observation], ratio: f64) -> Result<Self> {
        let opts = StepOptions {
            pruning: Pruning::new(ratio, PruneRule::Avavla)?,
            ..StepOptions::default()
        };
        let mut state = vec![EpisodeState::default(); obs.len()];
        model.step_batch(obs, &mut state, &opts)?;
        Ok(Self {
            model,
            obs,
            opts,
            state,
            times: Vec::new(),
            flops: 0,
            seq_len: 0,
        })
    }

    /// Times one step.
    fn step(&mut self) -> Result<()> {
        let f0 = ops::flops_so_far();
        let t = Instant::now();
        let out = self
            .model
            .step_batch(self.obs, &mut self.state, &self.opts)?;
        self.times.push(t.elapsed().as_secs_f64());
        self.flops = ops::flops_so_far() - f0;
        self.seq_len = out[0].seq_len;
        Ok(())
    }

    fn row(&self) -> BenchRow {
        let ms = median(self.times.clone()) * 1e3;
        let gflops = self.flops as f64 / 1e9;
        BenchRow {
            batch: self.obs.len(),
            ava: self.model.config().use_ava,
            prune_ratio: self.opts.pruning.ratio(),
            seq_len: self.seq_len,
            gflops_per_step: gflops,
            step_ms_median: ms,
            achieved_gflops: gflops / (ms / 1e3),
        }
    }
}

/// Median latency and FLOPs of one policy step of `model` on the episodes of `obs` (one
/// each, stepped together) at `ratio`, after one warm-up step.
pub fn measure_step(
    model: &VlaModel,
    obs: &[Observation],
    ratio: f64,
    iters: usize,
) -> Result<BenchRow> {
    let mut timer = StepTimer::new(model, obs, ratio)?;
    for _ in 0..iters.max(1) {
        timer.step()?;
    }
    Ok(timer.row())
}

/// Runs the benchmark for `cfg` (whose `use_ava` / `state_init` are overridden per row):
/// every row's model built first, then `opts.iters` rounds of one step per row, each
/// reported to `on_round` (the rounds done) as it ends.
pub fn run(
    cfg: &VlaConfig,
    tokenizer: &PromptTokenizer,
    opts: BenchOptions,
    mut on_round: impl FnMut(usize),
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
    let mut models = Vec::new();
    for ava in [true, false] {
        let mut variant = full.clone();
        variant.use_ava = ava;
        variant.state_init = ava;
        models.push(VlaModel::random_as(
            &variant,
            tokenizer.clone(),
            0,
            dev,
            opts.dtype,
        )?);
    }
    let (ava, oft) = (&models[0], &models[1]);
    let mut timers = Vec::new();
    for (model, &ratio) in PRUNE_RATIOS.iter().map(|r| (ava, r)).chain([(oft, &0.0)]) {
        timers.push(StepTimer::new(model, &obs, ratio)?);
    }
    for round in 1..=opts.iters.max(1) {
        for timer in &mut timers {
            timer.step()?;
        }
        on_round(round);
    }
    let rows: Vec<BenchRow> = timers.iter().map(StepTimer::row).collect();
    // AVA (unpruned) over OFT, round by round: the steps of a round ran a moment apart.
    let (ava_times, oft_times) = (&timers[0].times, &timers[timers.len() - 1].times);
    let ava_over_oft = median(
        ava_times
            .iter()
            .zip(oft_times)
            .map(|(a, o)| a / o)
            .collect(),
    );
    let seq_len = rows.iter().map(|r| r.seq_len).max().unwrap_or(0);
    let shape = (seq_len.max(256), cfg.llm.hidden, cfg.llm.mlp_hidden);
    let gemm_peak_gflops = gemm_gflops(shape, 10, dev, opts.dtype)?;
    Ok(BenchReport {
        preset: cfg.name.clone(),
        params,
        dtype: opts.dtype.as_str().to_string(),
        gemm_peak_gflops,
        packed_weights: ops::kernels::packs_weights() && dev.is_cpu() && opts.dtype == DType::F32,
        ava_over_oft,
        rows,
        host: crate::host::Host::this(),
    })
}
