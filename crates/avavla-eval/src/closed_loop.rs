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
use avavla_model::vla::Pruning;
use avavla_model::PolicyProcessor;
use avavla_model::{EpisodeState, Observation, PatchGrid, RgbImage, StepOptions, VlaModel};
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
    /// Token pruning of the model's visual tokens ([`evaluate`]; other policies ignore it).
    pub pruning: Pruning,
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
    /// Where omega looked (policies with omega only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub localisation: Option<Localisation>,
    /// Where the LLM's action read-out attended among the visual tokens (the model's
    /// unpruned runs; any variant).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub attention_localisation: Option<Localisation>,
}

#[derive(Debug, Clone, Serialize)]
pub struct SuiteResult {
    pub episodes: usize,
    pub successes: usize,
    pub rate: f64,
    pub tasks: BTreeMap<String, TaskResult>,
    /// Where omega looked over every task's steps (policies with omega only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub localisation: Option<Localisation>,
    /// [`TaskResult::attention_localisation`] over every task's steps.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub attention_localisation: Option<Localisation>,
}

/// The share of the visual tokens that omega ranks highest.
pub const LOCALISATION_TOP: f64 = 0.3;

/// Where omega looks, measured against the simulator's own segmentation
/// ([`Env::relevant_patches`]: the goal's objects, the cues and the gripper) at every
/// policy step of the evaluation episodes. A measurement only: nothing trains on it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Localisation {
    /// Policy steps measured.
    pub steps: usize,
    /// Mean over the steps of the share of the top [`LOCALISATION_TOP`] tokens by omega
    /// (both cameras ranked together; a tie at the cut counts in expectation) that show
    /// task-relevant pixels.
    pub top: f64,
    /// Mean over the steps of the share of all visual tokens that do: what a random
    /// choice of the same count gets in expectation.
    pub random: f64,
}

impl Localisation {
    /// Adds one step: `omega` and `relevant` over the same tokens.
    fn add(&mut self, omega: &[f32], relevant: &[bool]) {
        let n = omega.len();
        let k = ((LOCALISATION_TOP * n as f64).round() as usize).clamp(1, n);
        let mut sorted = omega.to_vec();
        sorted.sort_by(|a, b| b.total_cmp(a));
        let cut = sorted[k - 1];
        let above = omega.iter().filter(|&&w| w > cut).count();
        let tied = omega.iter().filter(|&&w| w == cut).count();
        let hits = |keep: &dyn Fn(f32) -> bool| {
            omega
                .iter()
                .zip(relevant)
                .filter(|(&w, &r)| r && keep(w))
                .count() as f64
        };
        let top = hits(&|w| w > cut) + hits(&|w| w == cut) * (k - above) as f64 / tied as f64;
        self.top += top / k as f64;
        self.random += relevant.iter().filter(|&&r| r).count() as f64 / n as f64;
        self.steps += 1;
    }

    /// Adds the sums of `other`.
    fn merge(&mut self, other: &Localisation) {
        self.top += other.top;
        self.random += other.random;
        self.steps += other.steps;
    }

    /// Adds the sums of `other`, if any, to `sum` (started when absent).
    fn merge_into(sum: &mut Option<Localisation>, other: Option<&Localisation>) {
        if let Some(other) = other {
            sum.get_or_insert_with(Localisation::default).merge(other);
        }
    }

    /// The sums as means.
    fn means(mut self) -> Self {
        let n = self.steps.max(1) as f64;
        self.top /= n;
        self.random /= n;
        self
    }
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
pub fn camera_images(obs: &avavla_sim::Observation) -> Vec<RgbImage> {
    obs.images
        .iter()
        .map(|px| RgbImage {
            width: obs.image_size,
            height: obs.image_size,
            data: px.clone(),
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
    pub omega: Option<Vec<PatchGrid>>,
    /// Where the LLM's action read-out attended among the visual tokens, per camera.
    pub visual_attention: Option<Vec<PatchGrid>>,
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
    /// Checks that the model takes the simulator's cameras in the simulator's order. An
    /// unpruned policy also reads where the LLM attends ([`Chunk::visual_attention`]).
    pub fn new(model: &'a VlaModel, options: StepOptions) -> anyhow::Result<Self> {
        let options = StepOptions {
            visual_attention: !options.pruning.is_on(),
            ..options
        };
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
                visual_attention: out.visual_attention,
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
    /// Sums of the steps' localisation of omega and of the LLM's attention, when the
    /// policy returns them.
    localisation: Option<Localisation>,
    attention_localisation: Option<Localisation>,
}

/// Adds where `grids` (one per camera) put their highest values in `env`'s current
/// frame to `tally`.
fn tally_localisation(
    env: &Env,
    grids: Option<&Vec<PatchGrid>>,
    tally: &mut Option<Localisation>,
) -> anyhow::Result<()> {
    let Some(grids) = grids else {
        return Ok(());
    };
    let grid = grids.first().map_or(1, |g| g.rows);
    let relevant = env.relevant_patches(grid).concat();
    let values: Vec<f32> = grids.iter().flat_map(|g| g.values.clone()).collect();
    anyhow::ensure!(
        values.len() == relevant.len(),
        "{} token values for {} patches of the cameras",
        values.len(),
        relevant.len()
    );
    tally
        .get_or_insert_with(Localisation::default)
        .add(&values, &relevant);
    Ok(())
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
                    last.omega = chunk.omega.clone();
                }
            }
            tally_localisation(&envs[i], chunk.omega.as_ref(), &mut tally.localisation)?;
            let attention = chunk.visual_attention.as_ref();
            tally_localisation(&envs[i], attention, &mut tally.attention_localisation)?;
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

/// Evaluates `model` on every task of `suite` (pruning `opts.pruning` of its visual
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
        pruning: opts.pruning,
        ..StepOptions::default()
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

/// Evaluates `policy` on every task of `suite` (`opts.pruning` is the model's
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
    let (mut localisation, mut attention) = (None, None);
    for task in suite.tasks() {
        let tally = run_task(policy, processor, &task, opts, bar)?;
        Localisation::merge_into(&mut localisation, tally.localisation.as_ref());
        Localisation::merge_into(&mut attention, tally.attention_localisation.as_ref());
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
                localisation: tally.localisation.map(Localisation::means),
                attention_localisation: tally.attention_localisation.map(Localisation::means),
            },
        );
    }
    Ok(SuiteResult {
        episodes,
        successes,
        rate: successes as f64 / episodes.max(1) as f64,
        tasks,
        localisation: localisation.map(Localisation::means),
        attention_localisation: attention.map(Localisation::means),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The share of the top k by omega that is relevant, averaged over every order in
    /// which ties could be broken (all permutations of the tokens as tie-breaker).
    fn naive_top_share(omega: &[f32], relevant: &[bool], k: usize) -> f64 {
        fn permutations(items: Vec<usize>) -> Vec<Vec<usize>> {
            if items.len() <= 1 {
                return vec![items];
            }
            let mut out = Vec::new();
            for i in 0..items.len() {
                let mut rest = items.clone();
                let first = rest.remove(i);
                for mut p in permutations(rest) {
                    p.insert(0, first);
                    out.push(p);
                }
            }
            out
        }
        let perms = permutations((0..omega.len()).collect());
        let total: f64 = perms
            .iter()
            .map(|order| {
                let mut idx = order.clone();
                idx.sort_by(|&a, &b| omega[b].total_cmp(&omega[a]));
                idx[..k].iter().filter(|&&j| relevant[j]).count() as f64 / k as f64
            })
            .sum();
        total / perms.len() as f64
    }

    #[test]
    fn localisation_counts_the_top_tokens_and_ties_in_expectation() {
        let cases: [(&[f32], &[bool]); 4] = [
            (
                &[1.9, 0.1, 0.1, 1.9, 0.1, 0.1],
                &[true, false, true, false, false, false],
            ),
            (
                &[0.5, 0.4, 0.3, 0.2, 0.1, 0.0],
                &[false, true, true, false, false, true],
            ),
            (&[1.0; 6], &[true, false, false, false, false, true]),
            (
                &[0.2, 0.9, 0.9, 0.9, 0.1, 0.9, 0.3],
                &[true, true, false, false, true, true, false],
            ),
        ];
        let mut all = Localisation::default();
        for (omega, relevant) in cases {
            let mut one = Localisation::default();
            one.add(omega, relevant);
            let k = ((LOCALISATION_TOP * omega.len() as f64).round() as usize).max(1);
            let want = naive_top_share(omega, relevant, k);
            assert!(
                (one.top - want).abs() < 1e-12,
                "{omega:?}: {} vs {want}",
                one.top
            );
            let share = relevant.iter().filter(|&&r| r).count() as f64 / relevant.len() as f64;
            assert!((one.random - share).abs() < 1e-12);
            all.merge(&one);
        }
        let means = all.means();
        assert_eq!(means.steps, 4);
        assert!((means.top - all.top / 4.0).abs() < 1e-12);
    }
}
