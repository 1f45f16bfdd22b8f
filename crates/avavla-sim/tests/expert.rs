//! The scripted expert solves every task, well within the episode limit.

use avavla_sim::{Env, SimConfig, TASKS};

const SEEDS: u64 = 50;

#[test]
fn expert_succeeds_on_every_task() {
    let cfg = SimConfig::default();
    let mut report = Vec::new();
    for task in TASKS.iter() {
        let mut ok = 0;
        let mut lens = Vec::new();
        for seed in 0..SEEDS {
            let mut env = Env::new(task, seed, &cfg);
            while !env.is_done() {
                let a = env.expert_action();
                env.step(&a);
            }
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
                while !env.is_done() {
                    let a = env.expert_action();
                    env.step(&a);
                }
                assert!(
                    env.is_success(),
                    "{} seed {seed} answer {answer}",
                    task.name
                );
            }
        }
    }
}
