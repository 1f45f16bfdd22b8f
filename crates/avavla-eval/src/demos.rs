//! Scripted-expert demonstrations written as a LeRobot v3.0 dataset (PNG frames in
//! parquet), the same format the trainer reads for real robot data.

use std::path::Path;

use anyhow::Context;
use avavla_data::{CameraSpec, FrameRecord, LeRobotWriter};
use avavla_sim::{record_expert_episode, SimConfig, Suite, CAMERA_NAMES};
use indicatif::{ProgressBar, ProgressStyle};

/// Control rate written to `info.json` (LIBERO's).
pub const FPS: f64 = 10.0;

/// Seeds of demonstration episodes start here; evaluation uses disjoint seeds.
pub const DEMO_SEED_BASE: u64 = 0;

/// Writes `episodes` expert episodes of `suites` (tasks taken round-robin) to `out`.
/// Returns the number of frames written.
pub fn write_demos(
    suites: &[Suite],
    episodes: usize,
    sim: &SimConfig,
    out: &Path,
    progress: bool,
) -> anyhow::Result<usize> {
    let tasks: Vec<_> = suites.iter().flat_map(|s| s.tasks()).collect();
    anyhow::ensure!(!tasks.is_empty(), "no tasks selected");
    let cameras: Vec<CameraSpec> = CAMERA_NAMES
        .iter()
        .map(|c| {
            CameraSpec::new(
                format!("observation.images.{c}"),
                sim.image_size,
                sim.image_size,
            )
        })
        .collect();
    let mut writer = LeRobotWriter::create(out, FPS, &cameras, 8, 7)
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
        let frames: Vec<FrameRecord> = episode
            .frames
            .into_iter()
            .map(|f| FrameRecord {
                images: f.images,
                state: f.proprio.to_vec(),
                action: f.action.to_vec(),
            })
            .collect();
        frames_written += frames.len();
        writer.add_episode(&episode.instruction, &frames)?;
        bar.inc(1);
    }
    writer.finish()?;
    bar.finish_and_clear();
    Ok(frames_written)
}
