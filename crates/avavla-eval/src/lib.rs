//! avavla-eval: the built-in benchmark's jobs around the simulator.
//!
//! [`demos`] writes scripted-expert demonstrations as a LeRobot v3.0 dataset;
//! [`closed_loop`] runs a checkpoint (through `VlaModel::step_batch`), or any other
//! [`closed_loop::ChunkPolicy`], in the simulator and scores it per task with 95 %
//! intervals; [`strip`] renders labelled omega heatmaps over the camera images. The
//! research jobs built on them (the quickstart's ablation, the probe, pretraining) live in
//! `avavla-lab`.

pub mod closed_loop;
pub mod demos;
pub mod strip;

use std::path::Path;

use anyhow::Context;
use avavla_data::{DatasetStatistics, UnnormStatistics, STATISTICS_FILE};

/// The statistics stored next to a checkpoint: `key`, or the file's only key (see
/// [`DatasetStatistics::select`]).
pub fn checkpoint_statistics_for(
    dir: &Path,
    key: Option<&str>,
) -> anyhow::Result<UnnormStatistics> {
    let stats = DatasetStatistics::for_checkpoint(dir)
        .with_context(|| format!("checkpoint {} has no usable statistics", dir.display()))?;
    let Some((stats, _)) = stats else {
        anyhow::bail!(
            "checkpoint {} has no {STATISTICS_FILE} (nor a config.json with norm_stats)",
            dir.display()
        );
    };
    let chosen = stats
        .select(key)
        .with_context(|| format!("checkpoint {}", dir.display()))?;
    Ok(chosen.clone())
}

/// [`checkpoint_statistics_for`] with the file's only key.
pub fn checkpoint_statistics(dir: &Path) -> anyhow::Result<UnnormStatistics> {
    checkpoint_statistics_for(dir, None)
}
