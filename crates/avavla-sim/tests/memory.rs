//! The memory tasks hide their answer: after the cue phase, for the same actions, every
//! frame of both cameras and the proprio state are identical whatever the answer, and
//! the expert's actions during the cue phase do not depend on it. The cue itself is
//! visible at frame 0 and the answer matters to the expert right after it.

use avavla_sim::world::ObjectKind;
use avavla_sim::{Env, Observation, SimConfig, Suite};

fn obs_eq(a: &Observation, b: &Observation) -> bool {
    a.images == b.images && a.proprio == b.proprio
}

#[test]
fn answer_invisible_after_cue() {
    let cfg = SimConfig::default();
    for task in Suite::Memory.tasks() {
        let cue = task.cue_frames;
        assert!(cue > 0);
        for seed in 0..8u64 {
            for leader in 0..task.num_candidates {
                // Every env replays the actions of the expert that knows answer `leader`:
                // that is as informed as a trajectory can be.
                let mut envs: Vec<Env> = (0..task.num_candidates)
                    .map(|a| Env::with_answer(&task, seed, &cfg, a))
                    .collect();
                assert!(envs
                    .iter()
                    .all(|e| e.instruction() == envs[0].instruction()));
                let first: Vec<Observation> = envs.iter().map(|e| e.observe()).collect();
                for a in 1..first.len() {
                    assert_ne!(
                        first[0].images[0], first[a].images[0],
                        "{}: cue not visible at frame 0 (seed {seed})",
                        task.name
                    );
                }
                let mut compared = 0;
                while !envs[leader].is_done() {
                    let t = envs[leader].t();
                    let obs: Vec<Observation> = envs.iter().map(|e| e.observe()).collect();
                    // Lifting the correct cup uncovers the block: from then on the frames
                    // legitimately differ.
                    let w = envs[leader].world();
                    let revealed = w.gripper.held.is_some_and(|h| {
                        w.objects[h].kind == ObjectKind::Cup && w.objects[h].pos[2] > 0.0
                    });
                    if t >= cue && !revealed {
                        for (a, o) in obs.iter().enumerate() {
                            assert!(
                                obs_eq(&obs[0], o),
                                "{}: seed {seed} frame {t} differs between answers 0 and {a}",
                                task.name
                            );
                        }
                        compared += 1;
                    }
                    let act = envs[leader].expert_action();
                    if t < cue {
                        for e in &envs {
                            assert_eq!(e.expert_action(), act, "{}: cue-phase action", task.name);
                        }
                    }
                    for e in envs.iter_mut() {
                        e.step(&act);
                    }
                }
                assert!(envs[leader].is_success());
                assert!(
                    compared >= 5,
                    "{}: compared only {compared} frames",
                    task.name
                );
                // Exactly one answer succeeds with these actions.
                let wins = envs.iter().filter(|e| e.is_success()).count();
                assert_eq!(wins, 1, "{} seed {seed}", task.name);
            }
        }
    }
}

#[test]
fn answer_matters_right_after_cue() {
    // The first post-cue chunk already depends on the answer, so memory is needed at
    // the very next policy step (what truncated BPTT can teach).
    let cfg = SimConfig::default();
    for task in Suite::Memory.tasks() {
        for seed in 0..8u64 {
            let acts: Vec<[f32; 7]> = (0..task.num_candidates)
                .map(|a| {
                    let mut e = Env::with_answer(&task, seed, &cfg, a);
                    for _ in 0..task.cue_frames {
                        let x = e.expert_action();
                        e.step(&x);
                    }
                    e.expert_action()
                })
                .collect();
            for a in 1..acts.len() {
                assert_ne!(acts[0], acts[a], "{} seed {seed}", task.name);
            }
        }
    }
}

#[test]
fn arm_locked_during_cue_whatever_the_policy_does() {
    // Even a policy that reacts to the cue (here: random actions that differ per answer)
    // reaches the first post-cue frame in an answer-independent state.
    use rand::{Rng, SeedableRng};
    let cfg = SimConfig::default();
    for task in Suite::Memory.tasks() {
        for seed in 0..4u64 {
            let after: Vec<Observation> = (0..task.num_candidates)
                .map(|a| {
                    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(100 + a as u64);
                    let mut e = Env::with_answer(&task, seed, &cfg, a);
                    while e.in_cue_phase() {
                        let mut act = [0.0f32; 7];
                        act.iter_mut()
                            .for_each(|v| *v = rng.random_range(-1.0..1.0));
                        e.step(&act);
                    }
                    assert_eq!(e.t(), task.cue_frames);
                    e.observe()
                })
                .collect();
            for o in &after[1..] {
                assert!(obs_eq(&after[0], o), "{} seed {seed}", task.name);
            }
        }
    }
}
