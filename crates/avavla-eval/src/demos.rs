//! Scripted-expert demonstrations written as a LeRobot v3.0 dataset (PNG frames in
//! parquet), the same format the trainer reads for real robot data.

use std::path::Path;

use anyhow::Context;
use avavla_sim::dataset::{add_episode, dataset_writer};
use avavla_sim::{record_expert_episode, SimConfig, Suite, TaskSpec};
use indicatif::{ProgressBar, ProgressStyle};

/// Seeds of demonstration episodes start here; evaluation uses disjoint seeds.
pub const DEMO_SEED_BASE: u64 = 0;

/// The round-robin cycle of demonstration tasks: every task of `suites` in order, each
/// `weight` times in a row where `weights` names it (once otherwise), so a task of weight
/// 3 gets three times the episodes of the others.
pub fn task_cycle<S: AsRef<str>>(
    suites: &[Suite],
    weights: &[(S, usize)],
) -> anyhow::Result<Vec<TaskSpec>> {
    let tasks: Vec<_> = suites.iter().flat_map(|s| s.tasks()).collect();
    anyhow::ensure!(!tasks.is_empty(), "no tasks selected");
    for (name, weight) in weights {
        let name = name.as_ref();
        anyhow::ensure!(
            tasks.iter().any(|t| t.name == name),
            "task weight for {name:?}: not a task of the selected suites (they have {})",
            tasks.iter().map(|t| t.name).collect::<Vec<_>>().join(", ")
        );
        anyhow::ensure!(
            *weight >= 1,
            "task weight for {name:?}: {weight}, expected >= 1"
        );
    }
    let weight = |t: &TaskSpec| {
        weights
            .iter()
            .rev()
            .find(|(n, _)| n.as_ref() == t.name)
            .map_or(1, |&(_, w)| w)
    };
    Ok(tasks
        .iter()
        .flat_map(|t| std::iter::repeat_n(*t, weight(t)))
        .collect())
}

/// Writes `episodes` expert episodes to `out`, their tasks taken round-robin from `tasks`
/// (see [`task_cycle`]). Returns the number of frames written.
pub fn write_demos(
    tasks: &[TaskSpec],
    episodes: usize,
    sim: &SimConfig,
    out: &Path,
    progress: bool,
) -> anyhow::Result<usize> {
    anyhow::ensure!(!tasks.is_empty(), "no tasks selected");
    let mut writer = dataset_writer(out, sim.image_size)
        .with_context(|| format!("creating dataset {}", out.display()))?;
    let bar = if progress {
        ProgressBar::new(episodes as u64).with_style(
            ProgressStyle::with_template("demos {bar:30} {pos}/{len} episodes {per_sec} eta {eta}")
                .expect("valid template"),
        )
    } else {
        ProgressBar::hidden()
    };
    let mut frames_written = 0;
    for i in 0..episodes {
        let task = &tasks[i % tasks.len()];
        let episode = record_expert_episode(task, DEMO_SEED_BASE + i as u64, sim);
        anyhow::ensure!(
            episode.success,
            "expert failed on {} seed {}: demonstrations must succeed",
            task.name,
            DEMO_SEED_BASE + i as u64
        );
        frames_written += add_episode(&mut writer, episode)?;
        bar.inc(1);
    }
    writer.finish()?;
    bar.finish_and_clear();
    Ok(frames_written)
}
