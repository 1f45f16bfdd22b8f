//! Closed-loop evaluation in the built-in simulator of any [`ChunkPolicy`] (the model
//! through `VlaModel::step_batch`, or the tests' oracles): every episode keeps its own
//! state, each predicted chunk of L_c actions is un-normalised with the statistics and
//! executed open loop (as OpenVLA-OFT does) until the episode ends, and success is scored
//! per task with a 95 % Wilson interval next to the task's chance level for a memoryless
//! policy.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::Context;
use avavla_data::UnnormStatistics;
use avavla_model::PolicyProcessor;
use avavla_model::{CameraImage, EpisodeState, Observation, OmegaGrid, StepOptions, VlaModel};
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
    /// Fraction of the model's visual tokens pruned ([`evaluate`]; other policies ignore it).
    pub prune_ratio: f64,
    /// Where to write one omega strip per task (first episode), if anywhere.
    pub strip_dir: Option<PathBuf>,
    /// Fully observable tasks without their distractors ([`SimConfig::target_only`]): a
    /// diagnostic of whether a policy can find the target at all.
    pub target_only: bool,
    /// Actions of each chunk executed before the policy observes again (OpenVLA-OFT's
    /// `num_open_loop_steps`); `None`: the whole chunk, as the policy was trained.
    pub open_loop_steps: Option<usize>,
}

#[derive(Debug, Clone, Serialize)]
pub struct TaskResult {
    pub episodes: usize,
    pub successes: usize,
    /// Failures that chose a wrong candidate (pressed, lifted or filled the wrong one);
    /// the other failures ran out of time.
    pub wrong: usize,
    /// Disagreement with the expert at the episodes' first state (drawn as the
    /// demonstrations' are): the mean |a - a*| over the translation components (dx, dy,
    /// dz) of the first chunk, in the normalised action space, where a* is the chunk the
    /// scripted expert would execute from that state (its privileged view; for memory
    /// tasks it knows the answer).
    pub expert_l1_first: f64,
    /// The same over the later chunks, at states the policy's own actions led to: much
    /// above `expert_l1_first`, the policy's errors compound off the demonstrations.
    pub expert_l1_later: f64,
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

/// The simulator's camera images as the model's.
pub(crate) fn camera_images(obs: &avavla_sim::Observation) -> Vec<CameraImage> {
    obs.images
        .iter()
        .map(|px| CameraImage {
            width: obs.image_size,
            height: obs.image_size,
            channels: 3,
            pixels: px.clone(),
        })
        .collect()
}

/// The simulator's observation as the policy's, with proprio normalised.
pub fn to_policy_observation(
    env: &Env,
    processor: &PolicyProcessor,
) -> anyhow::Result<(Observation, Vec<Vec<u8>>)> {
    let obs = env.observe();
    let mut proprio = obs.proprio.to_vec();
    processor.state(&mut proprio)?;
    let images = camera_images(&obs);
    Ok((
        Observation {
            images,
            proprio,
            instruction: env.instruction().to_string(),
        },
        obs.images,
    ))
}

/// One policy step of one episode: L_c actions in the normalised action space (the
/// harness un-normalises them with the statistics' action entry) and, for policies that
/// have it, omega per camera (drawn on the strips).
#[derive(Debug, Clone, PartialEq)]
pub struct Chunk {
    pub actions: Vec<Vec<f32>>,
    pub omega: Option<Vec<OmegaGrid>>,
}

/// What the closed loop evaluates: given the observations of a batch of running episodes
/// and each one's state, one [`Chunk`] per episode. The real model ([`ModelPolicy`]) and
/// the tests' oracles (replayed expert, constant and random actions) go through the same
/// loop, so what the oracles prove about the loop holds for the model's scores.
pub trait ChunkPolicy {
    /// Per-episode state, `Default` at the episode start (the model's r^{-1} = 0).
    type State: Default;
    /// Width and height of the camera images the policy takes; the simulator renders at it.
    fn image_size(&self) -> usize;
    /// The interval omega lives in (the strips' colour scale); `None`: no omega.
    fn omega_range(&self) -> Option<(f32, f32)> {
        None
    }
    /// One chunk per observation; `states[i]` belongs to `observations[i]`'s episode.
    fn act(
        &self,
        observations: &[Observation],
        states: &mut [Self::State],
    ) -> anyhow::Result<Vec<Chunk>>;
}

/// A checkpoint as a [`ChunkPolicy`]: `VlaModel::step_batch` with each episode's
/// recurrent state.
pub struct ModelPolicy<'a> {
    model: &'a VlaModel,
    options: StepOptions,
}

impl<'a> ModelPolicy<'a> {
    /// Checks that the model takes the simulator's cameras in the simulator's order.
    pub fn new(model: &'a VlaModel, options: StepOptions) -> anyhow::Result<Self> {
        let cameras = &model.config().cameras;
        anyhow::ensure!(
            cameras.iter().map(String::as_str).eq(CAMERA_NAMES),
            "the model's cameras ({}) are not the simulator's ({})",
            cameras.join(", "),
            CAMERA_NAMES.join(", ")
        );
        Ok(Self { model, options })
    }
}

impl ChunkPolicy for ModelPolicy<'_> {
    type State = EpisodeState;

    fn image_size(&self) -> usize {
        self.model.config().image_size
    }

    fn omega_range(&self) -> Option<(f32, f32)> {
        let cfg = self.model.config();
        cfg.use_ava.then(|| {
            let (lo, hi) = cfg.ava.omega_range();
            (lo as f32, hi as f32)
        })
    }

    fn act(
        &self,
        observations: &[Observation],
        states: &mut [EpisodeState],
    ) -> anyhow::Result<Vec<Chunk>> {
        Ok(self
            .model
            .step_batch(observations, states, &self.options)?
            .into_iter()
            .map(|out| Chunk {
                actions: out.actions,
                omega: out.omega,
            })
            .collect())
    }
}

/// What [`run_task`] counts.
#[derive(Default)]
struct TaskTally {
    successes: usize,
    wrong: usize,
    /// Sums of |a - a*| over translation components, and their numbers: first chunks,
    /// later chunks.
    expert_l1: [(f64, usize); 2],
}

/// Adds the chunk's disagreement with the expert's chunk from `env`'s state (the expert
/// rolled out on a copy of the episode) to `tally`; `actions` are normalised.
fn tally_expert_l1(
    env: &Env,
    actions: &[Vec<f32>],
    processor: &PolicyProcessor,
    tally: &mut (f64, usize),
) -> anyhow::Result<()> {
    let mut shadow = env.clone();
    for a in actions {
        if shadow.is_done() {
            break;
        }
        let expert = shadow.expert_action();
        shadow.step(&expert);
        let mut target = expert.to_vec();
        processor.normalize_actions(&mut target)?;
        for (p, e) in a.iter().zip(&target).take(3) {
            tally.0 += (p - e).abs() as f64;
            tally.1 += 1;
        }
    }
    Ok(())
}

fn mean((sum, n): (f64, usize)) -> f64 {
    sum / n.max(1) as f64
}

/// Runs `opts.episodes_per_task` episodes of `task`, at most [`MAX_BATCH`] at a time.
fn run_task<P: ChunkPolicy>(
    policy: &P,
    processor: &PolicyProcessor,
    task: &TaskSpec,
    opts: &EvalOptions,
    bar: &ProgressBar,
) -> anyhow::Result<TaskTally> {
    let sim = SimConfig {
        target_only: opts.target_only,
        image_size: policy.image_size(),
        ..SimConfig::default()
    };
    let mut tally = TaskTally::default();
    let seeds: Vec<u64> = (0..opts.episodes_per_task as u64)
        .map(|i| opts.seed_base + i)
        .collect();
    for (batch_index, batch) in seeds.chunks(MAX_BATCH).enumerate() {
        let mut envs: Vec<Env> = batch.iter().map(|&s| Env::new(task, s, &sim)).collect();
        let record = batch_index == 0;
        let strip = run_episodes(policy, processor, opts, task, &mut envs, record, &mut tally)?;
        tally.successes += envs.iter().filter(|e| e.is_success()).count();
        tally.wrong += envs.iter().filter(|e| e.is_failed()).count();
        bar.inc(envs.len() as u64);
        if let (Some(dir), false) = (&opts.strip_dir, strip.is_empty()) {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
            write_strip(
                &dir.join(format!("{}_omega_strip.png", task.name)),
                &strip,
                sim.image_size,
                &CAMERA_NAMES,
                policy.omega_range(),
            )?;
        }
    }
    Ok(tally)
}

/// Runs the episodes of `envs` to their ends, one chunk of every running episode per call
/// of the policy, and adds the chunks' disagreement with the expert to `tally`. Returns
/// the first episode's strip frames when `record` (none otherwise).
fn run_episodes<P: ChunkPolicy>(
    policy: &P,
    processor: &PolicyProcessor,
    opts: &EvalOptions,
    task: &TaskSpec,
    envs: &mut [Env],
    record: bool,
    tally: &mut TaskTally,
) -> anyhow::Result<Vec<StripFrame>> {
    let mut states: Vec<P::State> = envs.iter().map(|_| P::State::default()).collect();
    let mut strip = Vec::new();
    while envs.iter().any(|e| !e.is_done()) {
        let active: Vec<usize> = (0..envs.len()).filter(|&i| !envs[i].is_done()).collect();
        let mut observations = Vec::with_capacity(active.len());
        for &i in &active {
            let (obs, raw) = to_policy_observation(&envs[i], processor)?;
            if i == 0 && record {
                strip.push(StripFrame {
                    t: envs[i].t(),
                    images: raw,
                    omega: None,
                });
            }
            observations.push(obs);
        }
        let mut active_states: Vec<P::State> = active
            .iter()
            .map(|&i| std::mem::take(&mut states[i]))
            .collect();
        let chunks = policy
            .act(&observations, &mut active_states)
            .with_context(|| format!("policy step on task {}", task.name))?;
        anyhow::ensure!(
            chunks.len() == active.len(),
            "the policy returned {} chunks for {} episodes",
            chunks.len(),
            active.len()
        );
        for ((&i, state), mut chunk) in active.iter().zip(active_states).zip(chunks) {
            if let Some(n) = opts.open_loop_steps {
                chunk.actions.truncate(n);
            }
            // An empty chunk would never advance the episode.
            anyhow::ensure!(!chunk.actions.is_empty(), "the policy returned no actions");
            states[i] = state;
            if i == 0 && record {
                if let Some(last) = strip.last_mut() {
                    last.omega = chunk.omega;
                }
            }
            let later = &mut tally.expert_l1[usize::from(envs[i].t() > 0)];
            tally_expert_l1(&envs[i], &chunk.actions, processor, later)?;
            execute_chunk(&mut envs[i], chunk.actions, processor)?;
        }
    }
    Ok(strip)
}

/// Steps `env` with a chunk's (normalised) actions, un-normalised, until the episode ends.
fn execute_chunk(
    env: &mut Env,
    actions: Vec<Vec<f32>>,
    processor: &PolicyProcessor,
) -> anyhow::Result<()> {
    let mut actions = actions;
    processor.actions(&mut actions)?;
    for a in actions {
        if env.is_done() {
            break;
        }
        let a: [f32; 7] = a
            .try_into()
            .map_err(|_| anyhow::anyhow!("the simulator needs 7-D actions"))?;
        env.step(&a);
    }
    Ok(())
}

/// Evaluates `model` on every task of `suite` (pruning `opts.prune_ratio` of its visual
/// tokens): [`evaluate_policy`] with the model's [`ModelPolicy`] and its
/// [`PolicyProcessor`] over `stats` (checked against the model's widths).
pub fn evaluate(
    model: &VlaModel,
    stats: &UnnormStatistics,
    suite: Suite,
    opts: &EvalOptions,
    bar: &ProgressBar,
) -> anyhow::Result<SuiteResult> {
    let step = StepOptions {
        prune_ratio: opts.prune_ratio,
    };
    let processor = PolicyProcessor::new(model.config(), Some(stats.clone()))?;
    evaluate_policy(
        &ModelPolicy::new(model, step)?,
        &processor,
        suite,
        opts,
        bar,
    )
}

/// Evaluates `policy` on every task of `suite` (`opts.prune_ratio` is the model's
/// business, see [`evaluate`]).
pub fn evaluate_policy<P: ChunkPolicy>(
    policy: &P,
    processor: &PolicyProcessor,
    suite: Suite,
    opts: &EvalOptions,
    bar: &ProgressBar,
) -> anyhow::Result<SuiteResult> {
    let mut tasks = BTreeMap::new();
    let (mut episodes, mut successes) = (0, 0);
    for task in suite.tasks() {
        let tally = run_task(policy, processor, &task, opts, bar)?;
        let k = tally.successes;
        let n = opts.episodes_per_task;
        episodes += n;
        successes += k;
        tasks.insert(
            task.name.to_string(),
            TaskResult {
                episodes: n,
                successes: k,
                wrong: tally.wrong,
                expert_l1_first: mean(tally.expert_l1[0]),
                expert_l1_later: mean(tally.expert_l1[1]),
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
