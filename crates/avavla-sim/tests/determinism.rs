//! Same seed, same episode; arbitrary (even non-finite) actions never panic.

use avavla_sim::world::{BOUNDS_MAX, BOUNDS_MIN};
use avavla_sim::{record_expert_episode, Env, SimConfig, TASKS};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[test]
fn same_seed_same_frames_and_outcome() {
    let cfg = SimConfig::default();
    for task in TASKS.iter() {
        for seed in [3u64, 11] {
            let a = record_expert_episode(task, seed, &cfg);
            let b = record_expert_episode(task, seed, &cfg);
            assert_eq!(a.instruction, b.instruction);
            assert_eq!(a.success, b.success);
            assert_eq!(a.frames, b.frames, "{} seed {seed}", task.name);
            assert!(a
                .frames
                .iter()
                .all(|f| f.images.len() == 2 && f.images.iter().all(|im| im.len() == 64 * 64 * 3)));
        }
        // Different seeds give different scenes.
        let a = Env::new(task, 1, &cfg).observe();
        let b = Env::new(task, 2, &cfg).observe();
        assert_ne!(a.images[0], b.images[0], "{}", task.name);
    }
}

#[test]
fn random_and_garbage_actions_are_safe_and_deterministic() {
    let cfg = SimConfig {
        image_size: 32,
        ..SimConfig::default()
    };
    let specials = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 1e30, -1e30, 0.0];
    for task in TASKS.iter() {
        let run = || {
            let mut rng = ChaCha8Rng::seed_from_u64(5);
            let mut env = Env::new(task, 9, &cfg);
            let mut trace = Vec::new();
            for i in 0..task.max_steps + 5 {
                let mut a = [0.0f32; 7];
                for v in a.iter_mut() {
                    *v = if i % 7 == 3 {
                        specials[rng.random_range(0..specials.len())]
                    } else {
                        rng.random_range(-1.5..1.5)
                    };
                }
                let info = env.step(&a);
                let p = env.proprio();
                assert!(p.iter().all(|v| v.is_finite()));
                for k in 0..3 {
                    assert!(p[k] >= BOUNDS_MIN[k] - 1e-6 && p[k] <= BOUNDS_MAX[k] + 1e-6);
                }
                if i % 10 == 0 {
                    trace.push(env.observe());
                }
                if info.done {
                    assert!(info.t <= task.max_steps);
                }
            }
            assert!(env.is_done());
            (trace, env.is_success(), env.t())
        };
        assert_eq!(run(), run(), "{}", task.name);
    }
}

#[test]
fn step_after_done_is_a_no_op() {
    let cfg = SimConfig::default();
    let task = &TASKS[1];
    let mut env = Env::new(task, 0, &cfg);
    while !env.is_done() {
        let a = env.expert_action();
        env.step(&a);
    }
    let before = env.observe();
    let info = env.step(&[1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
    assert!(info.done && info.success);
    assert_eq!(env.observe(), before);
}
