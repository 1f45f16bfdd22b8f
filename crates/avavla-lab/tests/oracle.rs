//! The measuring instrument, proven on policies whose scores are known in advance, run
//! through the same loop as the model (`evaluate_policy`: the same chunking, the same
//! un-normalisation, the same episode end and scoring):
//! - the scripted expert's own actions, normalised with the statistics the harness
//!   un-normalises with and handed back in chunks of L_c from the current step, succeed
//!   on every task of both suites;
//! - on the memory tasks, the expert for another answer (same layout) never succeeds, and
//!   the expert for answer 0 (a memoryless guess) succeeds exactly where the answer is 0;
//! - a constant and a random policy stay at or below chance on the memory tasks and are
//!   far from solving the mdp tasks.
//!
//! The oracles see only what goes through the harness: they recognise their episode by
//! its first observation (images and normalised proprio) among expert episodes recorded
//! beforehand for the evaluation seeds, and count their own steps from there.

use std::cell::Cell;
use std::sync::OnceLock;

use avavla_data::{Dataset, DatasetStatistics, FeatureMap, UnnormStatistics};
use avavla_eval::closed_loop::{
    evaluate_policy, wilson95, Chunk, ChunkPolicy, EvalOptions, SuiteResult, EVAL_SEED_BASE,
};
use avavla_eval::demos::{task_cycle, write_demos};
use avavla_lab::ablation::{Plan, PRESET};
use avavla_model::vla::Pruning;
use avavla_model::{Observation, PolicyProcessor, VlaConfig};
use avavla_sim::{record_expert_episode, Env, Episode, SimConfig, Suite, TaskSpec};
use avavla_train::TrainConfig;
use indicatif::ProgressBar;

/// Episodes per task: at 20 of 20, the 95 % Wilson interval of the expert's rate starts
/// at 0.84; a single failed episode in 20 already fails the >= 95 % check.
const EPISODES: usize = 20;
const ACTION_DIM: usize = 7;

/// The quickstart's model config: the image size and chunk length under test.
fn preset() -> &'static VlaConfig {
    static CFG: OnceLock<VlaConfig> = OnceLock::new();
    CFG.get_or_init(|| VlaConfig::preset(PRESET).unwrap())
}

fn sim() -> SimConfig {
    SimConfig {
        image_size: preset().image_size,
        ..SimConfig::default()
    }
}

/// The statistics the quickstart's checkpoints carry: its demonstrations (same count, same
/// seeds) written as a dataset, read back, and reduced by the trainer's statistics call
/// with the trainer's default action mask. Built once for all tests.
fn statistics() -> &'static UnnormStatistics {
    static STATS: OnceLock<UnnormStatistics> = OnceLock::new();
    STATS.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let data = dir.path().join("data");
        let plan = Plan::new(false);
        let tasks = task_cycle(&Suite::ALL, plan.demo_task_weights).unwrap();
        write_demos(&tasks, plan.demo_episodes, &sim(), &data, false).unwrap();
        let dataset = Dataset::open(&data, &FeatureMap::default()).unwrap();
        let mask = TrainConfig::for_preset(PRESET, 1, 1).data.action_mask;
        DatasetStatistics::from_dataset(&dataset, "sim", mask)
            .unwrap()
            .get("sim")
            .unwrap()
            .clone()
    })
}

fn evaluate(policy: &impl ChunkPolicy, suite: Suite) -> SuiteResult {
    evaluate_open_loop(policy, suite, None)
}

/// [`evaluate`] executing only `open_loop_steps` actions of each chunk.
fn evaluate_open_loop(
    policy: &impl ChunkPolicy,
    suite: Suite,
    open_loop_steps: Option<usize>,
) -> SuiteResult {
    let opts = EvalOptions {
        episodes_per_task: EPISODES,
        seed_base: EVAL_SEED_BASE,
        pruning: Pruning::NONE,
        strip_dir: None,
        target_only: false,
        open_loop_steps,
    };
    let processor = PolicyProcessor::new(preset(), Some(statistics().clone())).unwrap();
    let result = evaluate_policy(policy, &processor, suite, &opts, &ProgressBar::hidden())
        .unwrap_or_else(|e| panic!("{suite}: {e:#}"));
    for (name, t) in &result.tasks {
        eprintln!(
            "{suite}/{name}: {}/{} = {:.1} % (chance {:.1} %)",
            t.successes,
            t.episodes,
            100.0 * t.rate,
            100.0 * t.chance
        );
    }
    result
}

/// One episode to replay: what the policy sees at the episode's first step, and the
/// normalised actions to take from there.
struct Script {
    first_images: Vec<Vec<u8>>,
    first_proprio: Vec<f32>,
    actions: Vec<Vec<f32>>,
}

impl Script {
    /// Recognised by `seen`'s first frame, acting as `acting` did.
    fn new(seen: &Episode, acting: &Episode) -> Script {
        let stats = statistics();
        let first = &seen.frames[0];
        let mut first_proprio = first.proprio.to_vec();
        stats.proprio.normalize(&mut first_proprio).unwrap();
        let actions = acting
            .frames
            .iter()
            .map(|f| {
                let mut a = f.action.to_vec();
                stats.action.normalize(&mut a).unwrap();
                a
            })
            .collect();
        Script {
            first_images: first.images.clone(),
            first_proprio,
            actions,
        }
    }

    fn starts(&self, obs: &Observation) -> bool {
        obs.proprio == self.first_proprio
            && obs
                .images
                .iter()
                .map(|i| &i.data)
                .eq(self.first_images.iter())
    }
}

/// Replays recorded actions: at each policy step, the next L_c of them (the last one
/// repeated past the end of the recording), then moves on by `stride` of them (what the
/// harness executes of a chunk).
struct Replay {
    scripts: Vec<Script>,
    stride: usize,
}

impl Replay {
    /// For every evaluation episode of `suite`: the expert of the same layout with the
    /// answer `answer(task, episode)` (the episode's own answer: the expert itself).
    fn new(suite: Suite, answer: impl Fn(&TaskSpec, &Episode) -> usize) -> Replay {
        let sim = sim();
        let mut scripts = Vec::new();
        for task in suite.tasks() {
            for i in 0..EPISODES as u64 {
                let seed = EVAL_SEED_BASE + i;
                let seen = record_expert_episode(&task, seed, &sim);
                let a = answer(&task, &seen);
                let acting = if a == seen.answer {
                    seen.clone()
                } else {
                    Env::with_answer(&task, seed, &sim, a).record_expert()
                };
                scripts.push(Script::new(&seen, &acting));
            }
        }
        Replay {
            scripts,
            stride: preset().chunk_len,
        }
    }
}

impl ChunkPolicy for Replay {
    /// (script, index of the next action), set at the episode's first step.
    type State = Option<(usize, usize)>;

    fn image_size(&self) -> usize {
        preset().image_size
    }

    fn act(
        &self,
        observations: &[Observation],
        states: &mut [Self::State],
    ) -> anyhow::Result<Vec<Chunk>> {
        observations
            .iter()
            .zip(states)
            .map(|(obs, state)| {
                let (script, next) = match state {
                    Some(s) => s,
                    None => {
                        let found = self.scripts.iter().position(|s| s.starts(obs));
                        let found = found.ok_or_else(|| {
                            anyhow::anyhow!(
                                "no recorded evaluation episode starts with this observation \
                                 ({:?})",
                                obs.instruction
                            )
                        })?;
                        state.insert((found, 0))
                    }
                };
                let actions = &self.scripts[*script].actions;
                let chunk = (*next..*next + preset().chunk_len)
                    .map(|k| actions[k.min(actions.len() - 1)].clone())
                    .collect();
                *next += self.stride;
                Ok(Chunk {
                    actions: chunk,
                    omega: None,
                    visual_attention: None,
                })
            })
            .collect()
    }
}

/// A policy that ignores what it sees: every action of every chunk is `next()`.
struct Blind<F: Fn() -> Vec<f32>>(F);

impl<F: Fn() -> Vec<f32>> ChunkPolicy for Blind<F> {
    type State = ();

    fn image_size(&self) -> usize {
        preset().image_size
    }

    fn act(&self, observations: &[Observation], _: &mut [()]) -> anyhow::Result<Vec<Chunk>> {
        Ok(observations
            .iter()
            .map(|_| Chunk {
                actions: (0..preset().chunk_len).map(|_| (self.0)()).collect(),
                omega: None,
                visual_attention: None,
            })
            .collect())
    }
}

/// Uniform values in [-1, 1] from a seeded SplitMix64 stream (the loop's order is fixed,
/// so the run is deterministic).
fn uniform(state: &Cell<u64>) -> f32 {
    let s = state.get().wrapping_add(0x9e37_79b9_7f4a_7c15);
    state.set(s);
    let mut z = s;
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^= z >> 31;
    ((z >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
}

#[test]
fn replayed_expert_succeeds_on_every_task() {
    // The statistics' q01 of dy (-0.73) clips the fastest -y steps of pick_place's carry
    // to the bowl (about 1 % of these episodes' actions, by at most 0.27 of a step); the
    // bowl still catches the block.
    for suite in Suite::ALL {
        for (name, t) in evaluate(&Replay::new(suite, |_, e| e.answer), suite).tasks {
            assert!(
                t.rate >= 0.95,
                "{suite}/{name}: the replayed expert scored {}/{}",
                t.successes,
                t.episodes
            );
        }
    }
}

/// Re-planning after 3 of each chunk's 8 actions (OpenVLA-OFT's `num_open_loop_steps`):
/// the harness executes exactly the chunk's first 3, so the replay, moving on by 3, stays
/// in step with its episode and still succeeds everywhere.
#[test]
fn the_expert_succeeds_when_only_part_of_each_chunk_is_executed() {
    let replay = Replay {
        stride: 3,
        ..Replay::new(Suite::Mdp, |_, e| e.answer)
    };
    for (name, t) in evaluate_open_loop(&replay, Suite::Mdp, Some(3)).tasks {
        assert!(
            t.rate >= 0.95,
            "mdp/{name}: the expert replayed 3 actions at a time scored {}/{}",
            t.successes,
            t.episodes
        );
    }
    // Executing fewer than the replay moves on by skips actions: the episodes go astray.
    let skipping = Replay {
        stride: 8,
        ..Replay::new(Suite::Mdp, |_, e| e.answer)
    };
    let rate = evaluate_open_loop(&skipping, Suite::Mdp, Some(3)).rate;
    assert!(rate <= 0.5, "a replay out of step still scored {rate:.2}");
}

#[test]
fn expert_for_another_answer_never_succeeds_on_memory_tasks() {
    let replay = Replay::new(Suite::Memory, |task, e| {
        (e.answer + 1) % task.num_candidates
    });
    for (name, t) in evaluate(&replay, Suite::Memory).tasks {
        assert_eq!(
            t.successes, 0,
            "memory/{name}: the expert for a wrong answer succeeded"
        );
        // It reaches its candidate, so every failure is a wrong choice, none a timeout.
        assert_eq!(
            t.wrong, t.episodes,
            "memory/{name}: the expert for a wrong answer was not scored as a wrong choice"
        );
    }
}

/// The expert for answer 0 whatever the episode's answer: a memoryless guess. It
/// succeeds exactly on the episodes whose answer is 0, about chance of them.
#[test]
fn fixed_guess_scores_its_share_of_answers_on_memory_tasks() {
    let sim = sim();
    let result = evaluate(&Replay::new(Suite::Memory, |_, _| 0), Suite::Memory);
    for task in Suite::Memory.tasks() {
        let t = &result.tasks[task.name];
        let zeros = (0..EPISODES as u64)
            .filter(|i| Env::new(&task, EVAL_SEED_BASE + i, &sim).answer() == 0)
            .count();
        assert_eq!(t.successes, zeros, "memory/{}", task.name);
        assert_eq!(
            t.wrong,
            t.episodes - zeros,
            "memory/{}: wrong choices",
            task.name
        );
        let [lo, hi] = t.ci95;
        assert!(
            lo <= t.chance && t.chance <= hi,
            "memory/{}: {}/{} is not consistent with chance {:.3}",
            task.name,
            t.successes,
            t.episodes,
            t.chance
        );
    }
}

/// Memory tasks: no evidence of doing better than chance, i.e. the rate is at most chance
/// plus the 95 % Wilson margin at this episode count (the interval's lower end is at or
/// below chance). A memoryless policy cannot beat chance in expectation (`TaskSpec::chance`),
/// and a harness that scored episodes wrongly (every ended episode, or every chosen
/// candidate, counted as a success) would put these policies far above it.
/// Mdp tasks: a blind policy is far from solving them; at most a quarter of the episodes.
fn assert_blind(policy: &impl ChunkPolicy, what: &str) {
    for (name, t) in evaluate(policy, Suite::Memory).tasks {
        let lower = wilson95(t.successes, t.episodes)[0];
        assert!(
            lower <= t.chance,
            "memory/{name}: {what} scored {}/{} (95 % interval from {lower:.3}) above chance {:.3}",
            t.successes,
            t.episodes,
            t.chance
        );
    }
    for (name, t) in evaluate(policy, Suite::Mdp).tasks {
        assert!(
            t.rate <= 0.25,
            "mdp/{name}: {what} scored {}/{}",
            t.successes,
            t.episodes
        );
    }
}

#[test]
fn constant_policy_is_at_or_below_chance() {
    assert_blind(&Blind(|| vec![0.0; ACTION_DIM]), "the zero action");
}

#[test]
fn random_policy_is_at_or_below_chance() {
    let state = Cell::new(7);
    assert_blind(
        &Blind(|| (0..ACTION_DIM).map(|_| uniform(&state)).collect()),
        "uniform random actions",
    );
}
