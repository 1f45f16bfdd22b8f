//! The scripted expert solves every task, well within the episode limit.

use avavla_sim::{Env, SimConfig, TASKS};

const SEEDS: u64 = 50;

/// Steps `env` with the scripted expert's actions until the episode ends.
fn run_expert(env: &mut Env) {
    while !env.is_done() {
        let a = env.expert_action();
        env.step(&a);
    }
}

#[test]
fn expert_succeeds_on_every_task() {
    let cfg = SimConfig::default();
    let mut report = Vec::new();
    for task in TASKS.iter() {
        let mut ok = 0;
        let mut lens = Vec::new();
        for seed in 0..SEEDS {
            let mut env = Env::new(task, seed, &cfg);
            run_expert(&mut env);
            if env.is_success() {
                ok += 1;
                lens.push(env.t());
            }
        }
        let rate = ok as f64 / SEEDS as f64;
        let max = lens.iter().copied().max().unwrap_or(0);
        let mean = lens.iter().sum::<usize>() as f64 / lens.len().max(1) as f64;
        report.push(format!(
            "{:<13} success {:>5.1}%  length mean {:>5.1} max {:>3} / limit {}",
            task.name,
            100.0 * rate,
            mean,
            max,
            task.max_steps
        ));
        assert!(rate >= 0.95, "{}: expert success {rate}", task.name);
        // Leave a policy room to be slower than the expert.
        assert!(
            max as f64 <= 0.8 * task.max_steps as f64,
            "{}: expert needs {max} of {} steps",
            task.name,
            task.max_steps
        );
    }
    println!("{}", report.join("\n"));
}

#[test]
fn every_answer_is_solvable() {
    let cfg = SimConfig::default();
    for task in TASKS.iter() {
        for answer in 0..task.num_candidates {
            for seed in 0..5 {
                let mut env = Env::with_answer(task, seed, &cfg, answer);
                assert_eq!(env.answer(), answer);
                run_expert(&mut env);
                assert!(
                    env.is_success(),
                    "{} seed {seed} answer {answer}",
                    task.name
                );
            }
        }
    }
}

/// `target_only` scenes: a fully observable task keeps only its goal's objects (one
/// button or cup, or the target block and bowl), the same start pose and instruction, and
/// the expert still solves it; memory tasks are unchanged.
#[test]
fn target_only_scenes_keep_the_goal_objects_and_stay_solvable() {
    use avavla_sim::Suite;
    let full = SimConfig::default();
    let solo = SimConfig {
        target_only: true,
        ..SimConfig::default()
    };
    for task in TASKS.iter() {
        for seed in 0..10 {
            let (a, mut b) = (Env::new(task, seed, &full), Env::new(task, seed, &solo));
            assert_eq!(a.instruction(), b.instruction());
            assert_eq!(a.world().gripper.pos, b.world().gripper.pos);
            let kept = b.world().objects.len();
            match task.suite {
                Suite::Mdp => {
                    let expected = if task.num_candidates == 4 { 2 } else { 1 };
                    assert_eq!(kept, expected, "{} seed {seed}", task.name);
                    // The kept objects are the full scene's goal objects, in place.
                    for o in &b.world().objects {
                        assert!(a
                            .world()
                            .objects
                            .iter()
                            .any(|f| f.pos == o.pos && f.color == o.color));
                    }
                }
                Suite::Memory => assert_eq!(kept, a.world().objects.len()),
            }
            run_expert(&mut b);
            assert!(
                b.is_success(),
                "{} seed {seed}: expert failed alone",
                task.name
            );
        }
    }
}
