//! Recorded episodes as a LeRobot v3.0 dataset, the format the trainer reads for real
//! robot data: each camera as `observation.images.<camera>` (PNG frames in parquet), the
//! 8-D proprio as `observation.state`, the 7-D action, at [`FPS`].

use std::path::Path;

use avavla_data::{CameraSpec, FrameRecord, LeRobotWriter, Result};

use crate::env::{Episode, CAMERA_NAMES};

/// Control rate written to `info.json` (LIBERO's).
pub const FPS: f64 = 10.0;

/// A dataset writer at `dir` for episodes rendered at `image_size` pixels.
pub fn dataset_writer(dir: &Path, image_size: usize) -> Result<LeRobotWriter> {
    let cameras: Vec<CameraSpec> = CAMERA_NAMES
        .iter()
        .map(|c| CameraSpec::new(format!("observation.images.{c}"), image_size, image_size))
        .collect();
    LeRobotWriter::create(dir, FPS, &cameras, 8, 7)
}

/// Adds `episode` to `writer` under its instruction; returns its number of frames.
pub fn add_episode(writer: &mut LeRobotWriter, episode: Episode) -> Result<usize> {
    let frames: Vec<FrameRecord> = episode
        .frames
        .into_iter()
        .map(|f| FrameRecord {
            images: f.images,
            state: f.proprio.to_vec(),
            action: f.action.to_vec(),
        })
        .collect();
    writer.add_episode(&episode.instruction, &frames)?;
    Ok(frames.len())
}
