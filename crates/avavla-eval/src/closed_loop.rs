//! Closed-loop evaluation in the built-in simulator through `Policy`'s batched step:
//! every episode keeps its own recurrent state, each predicted chunk of L_c actions is
//! executed open loop (as OpenVLA-OFT does), and success is scored per task with a 95 %
//! Wilson interval next to the task's chance level for a memoryless policy.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::Context;
use avavla_data::UnnormStatistics;
use avavla_model::{CameraImage, EpisodeState, Observation, StepOptions, VlaModel};
use avavla_sim::{Env, SimConfig, Suite, TaskSpec, CAMERA_NAMES};
use indicatif::ProgressBar;
use serde::Serialize;

use crate::strip::{write_strip, StripFrame};

/// Evaluation seeds start here, far from the demonstration seeds.
pub const EVAL_SEED_BASE: u64 = 1_000_000;

/// Episodes stepped together through the batched policy step.
const MAX_BATCH: usize = 32;

#[derive(Debug, Clone)]
pub struct EvalOptions {
    pub episodes_per_task: usize,
    pub seed_base: u64,
    pub prune_ratio: f64,
    /// Where to write one omega strip per task (first episode), if anywhere.
    pub strip_dir: Option<PathBuf>,
}

#[derive(Debug, Clone, Serialize)]
pub struct TaskResult {
    pub episodes: usize,
    pub successes: usize,
    pub rate: f64,
    pub chance: f64,
    /// 95 % Wilson score interval of the success rate.
    pub ci95: [f64; 2],
}

#[derive(Debug, Clone, Serialize)]
pub struct SuiteResult {
    pub episodes: usize,
    pub successes: usize,
    pub rate: f64,
    pub tasks: BTreeMap<String, TaskResult>,
}

/// 95 % Wilson score interval for `k` successes out of `n`.
pub fn wilson95(k: usize, n: usize) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    let (z, n, p) = (1.96f64, n as f64, k as f64 / n as f64);
    let centre = (p + z * z / (2.0 * n)) / (1.0 + z * z / n);
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / (1.0 + z * z / n);
    [(centre - half).max(0.0), (centre + half).min(1.0)]
}

/// The simulator's observation as the policy's, with proprio normalised.
pub fn to_policy_observation(
    env: &Env,
    stats: &UnnormStatistics,
) -> anyhow::Result<(Observation, Vec<Vec<u8>>)> {
    let obs = env.observe();
    let mut proprio = obs.proprio.to_vec();
    stats.proprio.normalize(&mut proprio)?;
    let images = obs
        .images
        .iter()
        .map(|px| CameraImage {
            width: obs.image_size,
            height: obs.image_size,
            channels: 3,
            pixels: px.clone(),
        })
        .collect();
    Ok((
        Observation {
            images,
            proprio,
            instruction: env.instruction().to_string(),
        },
        obs.images,
    ))
}

/// Runs `opts.episodes_per_task` episodes of `task`; returns successes.
fn run_task(
    model: &VlaModel,
    stats: &UnnormStatistics,
    task: &TaskSpec,
    opts: &EvalOptions,
    bar: &ProgressBar,
) -> anyhow::Result<usize> {
    let cfg = model.config();
    let sim = SimConfig {
        image_size: cfg.image_size,
        ..SimConfig::default()
    };
    let step_opts = StepOptions {
        prune_ratio: opts.prune_ratio,
    };
    let mut successes = 0;
    let seeds: Vec<u64> = (0..opts.episodes_per_task as u64)
        .map(|i| opts.seed_base + i)
        .collect();
    for (batch_index, batch) in seeds.chunks(MAX_BATCH).enumerate() {
        let mut envs: Vec<Env> = batch.iter().map(|&s| Env::new(task, s, &sim)).collect();
        let mut states = vec![EpisodeState::default(); envs.len()];
        let mut strip = Vec::new();
        while envs.iter().any(|e| !e.is_done()) {
            let active: Vec<usize> = (0..envs.len()).filter(|&i| !envs[i].is_done()).collect();
            let mut observations = Vec::with_capacity(active.len());
            for &i in &active {
                let (obs, raw) = to_policy_observation(&envs[i], stats)?;
                if i == 0 && batch_index == 0 {
                    strip.push(StripFrame {
                        t: envs[i].t(),
                        images: raw,
                        omega: None,
                    });
                }
                observations.push(obs);
            }
            let mut active_states: Vec<EpisodeState> = active
                .iter()
                .map(|&i| std::mem::take(&mut states[i]))
                .collect();
            let outputs = model
                .step_batch(&observations, &mut active_states, &step_opts)
                .with_context(|| format!("policy step on task {}", task.name))?;
            for ((&i, state), out) in active.iter().zip(active_states).zip(outputs) {
                states[i] = state;
                if i == 0 && batch_index == 0 {
                    if let Some(last) = strip.last_mut() {
                        last.omega = out.omega.clone();
                    }
                }
                for action in &out.actions {
                    if envs[i].is_done() {
                        break;
                    }
                    let mut a = action.clone();
                    stats.action.unnormalize(&mut a)?;
                    let a: [f32; 7] = a
                        .try_into()
                        .map_err(|_| anyhow::anyhow!("the simulator needs 7-D actions"))?;
                    envs[i].step(&a);
                }
            }
        }
        successes += envs.iter().filter(|e| e.is_success()).count();
        bar.inc(envs.len() as u64);
        if let (Some(dir), false) = (&opts.strip_dir, strip.is_empty()) {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
            let (lo, hi) = cfg.ava.omega_range();
            write_strip(
                &dir.join(format!("{}_omega_strip.png", task.name)),
                &strip,
                cfg.image_size,
                &CAMERA_NAMES,
                cfg.use_ava.then_some((lo as f32, hi as f32)),
            )?;
        }
    }
    Ok(successes)
}

/// Evaluates `model` on every task of `suite`.
pub fn evaluate(
    model: &VlaModel,
    stats: &UnnormStatistics,
    suite: Suite,
    opts: &EvalOptions,
    bar: &ProgressBar,
) -> anyhow::Result<SuiteResult> {
    let mut tasks = BTreeMap::new();
    let (mut episodes, mut successes) = (0, 0);
    for task in suite.tasks() {
        let k = run_task(model, stats, &task, opts, bar)?;
        let n = opts.episodes_per_task;
        episodes += n;
        successes += k;
        tasks.insert(
            task.name.to_string(),
            TaskResult {
                episodes: n,
                successes: k,
                rate: k as f64 / n.max(1) as f64,
                chance: task.chance,
                ci95: wilson95(k, n),
            },
        );
    }
    Ok(SuiteResult {
        episodes,
        successes,
        rate: successes as f64 / episodes.max(1) as f64,
        tasks,
    })
}
