//! Shared fixtures: small LeRobot datasets recorded from the built-in simulator, and
//! tiny training configs.

#![allow(dead_code)]

use std::path::{Path, PathBuf};

use std::collections::HashMap;

use avavla_data::{Dataset, DatasetStatistics, FeatureMap, UnnormStatistics};
use avavla_model::{PromptTokenizer, VlaConfig};
use avavla_sim::dataset::{add_episode, dataset_writer};
use avavla_sim::{record_expert_episode, SimConfig, Suite};
use avavla_train::params::initial_parameters;
use avavla_train::TrainConfig;
use candle_core::{Device, Tensor};

/// Runs candle single-threaded in the tests. libtest already runs one test per core, and
/// candle's CPU worker pool spin-waits for its workers: with both competing for 2 cores,
/// every op pays for the contention (measured: tiny's backward pass 2.5x slower). Set
/// before the first tensor op of the process (the pool reads it once); every test sets
/// the same value, so the order does not matter.
pub fn single_threaded() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        for var in ["CANDLE_NUM_THREADS", "RAYON_NUM_THREADS"] {
            if std::env::var_os(var).is_none() {
                std::env::set_var(var, "1");
            }
        }
    });
}

/// Writes `episodes` expert episodes of the MDP suite (cycling through its tasks), each
/// cut to its first `frames` frames, at `image_size` pixels, as a LeRobot dataset.
pub fn sim_dataset(dir: &Path, episodes: usize, frames: usize, image_size: usize) -> PathBuf {
    single_threaded();
    let sim = SimConfig {
        image_size,
        ..SimConfig::default()
    };
    let mut writer = dataset_writer(dir, image_size).unwrap();
    let tasks = Suite::Mdp.tasks();
    let mut k = 0u64;
    for _ in 0..episodes {
        // Some tasks' expert episodes are short; take (task, seed) pairs in turn until
        // one is long enough.
        let mut ep = loop {
            let ep = record_expert_episode(&tasks[k as usize % tasks.len()], k, &sim);
            k += 1;
            if ep.frames.len() >= frames {
                break ep;
            }
            assert!(k < 1000, "no sim episode of {frames} frames");
        };
        ep.frames.truncate(frames);
        add_episode(&mut writer, ep).unwrap();
    }
    writer.finish().unwrap();
    dir.to_path_buf()
}

pub fn open(dir: &Path) -> Dataset {
    Dataset::open(dir, &FeatureMap::default()).unwrap()
}

/// A `tiny` config: windows of T = 4 every 8 frames (two per 33-frame episode), a
/// metrics line every step, a checkpoint only at the end.
pub fn tiny_config(steps: usize, batch: usize) -> TrainConfig {
    let text = format!(
        "steps = {steps}\nbatch_size = {batch}\nlog_every = 1\ncheckpoint_every = 0\n\
         [model]\npreset = \"tiny\"\n[data]\nstart_stride = 8\n"
    );
    TrainConfig::from_toml(&text, "test config").unwrap()
}

/// What a test needs to build `tiny`'s batches over a dataset by hand.
pub struct TinyParts {
    pub cfg: TrainConfig,
    pub model: VlaConfig,
    pub tokenizer: PromptTokenizer,
    pub params: HashMap<String, Tensor>,
    /// The dataset's statistics (its folder's key).
    pub stats: UnnormStatistics,
}

/// [`tiny_config`] at batch `batch` (one step) over the dataset `ds` in the folder `ds`,
/// with its initial parameters and statistics, on the CPU.
pub fn tiny_parts(ds: &Dataset, batch: usize) -> TinyParts {
    let cfg = tiny_config(1, batch);
    let (model, tokenizer, params) = initial_parameters(&cfg, &ds.tasks, &Device::Cpu).unwrap();
    let stats = DatasetStatistics::from_dataset(ds, "ds", None).unwrap();
    TinyParts {
        cfg,
        model,
        tokenizer,
        params,
        stats: stats.get("ds").unwrap().clone(),
    }
}
