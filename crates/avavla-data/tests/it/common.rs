//! Synthetic datasets for the tests: random images and vectors from a seeded ChaCha RNG.

use std::path::Path;

use avavla_data::{CameraSpec, FrameRecord, LeRobotWriter, WriterConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub const CAM_MAIN: &str = "observation.images.image";
pub const CAM_WRIST: &str = "observation.images.wrist_image";

/// What was written, to compare the read-back against.
pub struct Written {
    pub tasks: Vec<String>,
    pub episodes: Vec<(String, Vec<FrameRecord>)>,
    pub cameras: Vec<CameraSpec>,
}

pub fn cameras() -> Vec<CameraSpec> {
    // Two different sizes so that a mix-up of cameras cannot pass.
    vec![
        CameraSpec::new(CAM_MAIN, 16, 16),
        CameraSpec::new(CAM_WRIST, 32, 24),
    ]
}

pub fn random_frames(
    rng: &mut ChaCha8Rng,
    cams: &[CameraSpec],
    n: usize,
    state_dim: usize,
    action_dim: usize,
) -> Vec<FrameRecord> {
    (0..n)
        .map(|_| FrameRecord {
            images: cams
                .iter()
                .map(|c| {
                    (0..c.height * c.width * 3)
                        .map(|_| rng.random::<u8>())
                        .collect()
                })
                .collect(),
            state: (0..state_dim)
                .map(|_| rng.random_range(-2.0f32..2.0))
                .collect(),
            action: (0..action_dim)
                .map(|_| rng.random_range(-1.0f32..1.0))
                .collect(),
        })
        .collect()
}

/// 3 episodes of 5, 9 and 3 frames, 2 tasks (A, B, A), state 8, action 7.
pub fn write_small(dir: &Path, config: Option<WriterConfig>) -> Written {
    let cams = cameras();
    let config = config.unwrap_or_else(|| WriterConfig::new(10.0, cams.clone(), 8, 7));
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let tasks = [
        "pick up the red block".to_string(),
        "open the top drawer".to_string(),
    ];
    let plan = [(0usize, 5usize), (1, 9), (0, 3)];
    let mut w = LeRobotWriter::create_with(dir, config.clone()).unwrap();
    let mut episodes = Vec::new();
    for (t, n) in plan {
        let frames = random_frames(
            &mut rng,
            &config.cameras,
            n,
            config.state_dim,
            config.action_dim,
        );
        w.add_episode(&tasks[t], &frames).unwrap();
        episodes.push((tasks[t].clone(), frames));
    }
    w.finish().unwrap();
    Written {
        tasks: tasks.to_vec(),
        episodes,
        cameras: config.cameras,
    }
}
