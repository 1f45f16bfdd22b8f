//! Training checkpoints: writing them atomically, keeping the newest few, finding the one to
//! resume from, and reading it back; and the final model directory.
//!
//! Layout of an output folder `OUT`:
//!
//! ```text
//! OUT/train_config.toml                   the config the run started with
//! OUT/metrics.jsonl                       one JSON object per log step
//! OUT/training_curves.png                 the curves, redrawn at the end
//! OUT/checkpoints/latest                  text: name of the newest checkpoint folder
//! OUT/checkpoints/step-000123/
//!     config.toml, model.safetensors, tokenizer.json   the model (see below for LoRA)
//!     dataset_statistics.json             q01/q99 statistics used to normalise
//!     optimizer.safetensors               AdamW moments: exp_avg.NAME, exp_avg_sq.NAME;
//!                                         Muon buffers: momentum_buffer.NAME
//!     trainer_state.json                  step, config hash, sampler position, dataset
//!     adapter_config.json                 LoRA runs only (r, lora_alpha, groups)
//! OUT/final/                              plain model checkpoint + dataset_statistics.json
//! ```
//!
//! Without LoRA a step folder is itself a loadable model checkpoint. With LoRA its
//! `model.safetensors` holds base weights plus adapters (see [`crate::lora`]), which
//! `VlaModel::load` refuses; `OUT/final/` is always merged. Every folder is written
//! through `avavla_fs::write_dir` (a hidden sibling renamed into place when complete), so
//! a crash or a failed write leaves the previous checkpoints as they were and never a
//! partial one under a `step-*` name; `latest` is updated (atomically, by rename) only
//! after the folder is in place, and old folders are pruned only after that. Hidden
//! leftovers of interrupted writes are removed when a run starts.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use avavla_data::{DatasetStatistics, STATISTICS_FILE};
use avavla_model::checkpoint::{read_config_and_tokenizer, write_checkpoint_files, WEIGHTS_FILE};
use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainError};
use crate::grounding::{self, GroundingHead};
use crate::lora::{merge_tensors, AdapterConfig, ADAPTER_CONFIG_FILE};
use crate::optim::Optimizer;
use crate::params::{check_parameters, load_safetensors, ParamStore};

pub const CHECKPOINTS_DIR: &str = "checkpoints";
pub const LATEST_FILE: &str = "latest";
pub const FINAL_DIR: &str = "final";
pub const OPTIMIZER_FILE: &str = "optimizer.safetensors";
pub const TRAINER_STATE_FILE: &str = "trainer_state.json";
/// Version of the trainer_state.json layout.
pub const STATE_FORMAT: u32 = 1;

/// What identifies the dataset a run trains on, checked on resume.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct DatasetFingerprint {
    pub episodes: usize,
    pub frames: usize,
    pub tasks: usize,
    pub windows_per_epoch: usize,
}

/// `trainer_state.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainerState {
    pub format: u32,
    /// Optimiser steps completed.
    pub step: usize,
    pub total_steps: usize,
    /// [`crate::config::TrainConfig::config_hash`] of the run.
    pub config_hash: String,
    /// [`crate::config::TrainConfig::resume_identity`], to name what changed on a mismatch.
    pub config: serde_json::Value,
    /// Seed of the window order; with `micro_batches` the whole sampler position (the
    /// order is a pure function of both, see [`crate::batch`]).
    pub seed: u64,
    /// Micro-batches drawn so far.
    pub micro_batches: u64,
    pub dataset: DatasetFingerprint,
    /// The key of the statistics in `dataset_statistics.json`.
    pub unnorm_key: String,
}

impl TrainerState {
    fn load(path: &Path) -> Result<Self> {
        let state: TrainerState = avavla_fs::read_json(path)?;
        if state.format != STATE_FORMAT {
            return Err(TrainError::checkpoint(
                path,
                format!(
                    "format {} (this trainer reads {STATE_FORMAT})",
                    state.format
                ),
            ));
        }
        Ok(state)
    }
}

/// Everything one training checkpoint holds.
pub struct Snapshot<'a> {
    pub store: &'a ParamStore,
    pub optimizer: &'a Optimizer,
    pub state: &'a TrainerState,
    pub stats: &'a DatasetStatistics,
    /// The grounding loss's head (not part of the model), when the run trains one.
    pub grounding: Option<&'a GroundingHead>,
}

/// `OUT/checkpoints/step-NNNNNN`.
pub fn step_dir(out: &Path, step: usize) -> PathBuf {
    out.join(CHECKPOINTS_DIR).join(format!("step-{step:06}"))
}

fn step_of(name: &str) -> Option<usize> {
    name.strip_prefix("step-")?.parse().ok()
}

/// The files of a training checkpoint, written into the (temporary) folder `dir`.
fn write_snapshot_files(dir: &Path, s: &Snapshot) -> Result<()> {
    let store = s.store;
    write_checkpoint_files(
        dir,
        store.config(),
        &store.checkpoint_tensors(),
        store.tokenizer(),
    )?;
    if let Some(adapter) = store.adapter_config() {
        adapter.save(dir)?;
    }
    s.stats.save(dir.join(STATISTICS_FILE))?;
    if let Some(head) = s.grounding {
        let path = dir.join(grounding::HEAD_FILE);
        candle_core::safetensors::save(&head.tensors(), &path)
            .map_err(|e| TrainError::checkpoint(&path, e.to_string()))?;
    }
    let opt_path = dir.join(OPTIMIZER_FILE);
    candle_core::safetensors::save(&s.optimizer.state_tensors(), &opt_path)
        .map_err(|e| TrainError::checkpoint(&opt_path, e.to_string()))?;
    let state_path = dir.join(TRAINER_STATE_FILE);
    Ok(avavla_fs::write_json(&state_path, s.state)?)
}

/// Writes the checkpoint of `snapshot.state.step`, points `latest` at it and removes all
/// but the newest `keep_last` step folders. Returns the new folder.
pub fn save(out: &Path, snapshot: &Snapshot, keep_last: usize) -> Result<PathBuf> {
    let dir = step_dir(out, snapshot.state.step);
    avavla_fs::write_dir(&dir, |tmp| write_snapshot_files(tmp, snapshot))?;
    let root = out.join(CHECKPOINTS_DIR);
    let name = dir
        .file_name()
        .expect("step folders have a name")
        .to_string_lossy()
        .to_string();
    let latest = root.join(LATEST_FILE);
    avavla_fs::write_file(&latest, format!("{name}\n").as_bytes())?;
    let mut steps = list_steps(&root)?;
    steps.sort_unstable();
    let excess = steps.len().saturating_sub(keep_last.max(1));
    for (step, path) in steps.into_iter().take(excess) {
        if step != snapshot.state.step {
            std::fs::remove_dir_all(&path).map_err(|e| TrainError::io(&path, e))?;
        }
    }
    Ok(dir)
}

/// Step folders under `root`, as (step, path).
fn list_steps(root: &Path) -> Result<Vec<(usize, PathBuf)>> {
    if !root.is_dir() {
        return Ok(Vec::new());
    }
    let mut out = Vec::new();
    for entry in std::fs::read_dir(root).map_err(|e| TrainError::io(root, e))? {
        let entry = entry.map_err(|e| TrainError::io(root, e))?;
        let name = entry.file_name().to_string_lossy().to_string();
        if let Some(step) = step_of(&name) {
            if entry.path().is_dir() {
                out.push((step, entry.path()));
            }
        }
    }
    Ok(out)
}

/// Whether `out` already holds training checkpoints.
pub fn has_checkpoints(out: &Path) -> Result<bool> {
    Ok(!list_steps(&out.join(CHECKPOINTS_DIR))?.is_empty())
}

/// Removes hidden leftovers of interrupted checkpoint writes under `OUT/checkpoints`.
pub fn remove_partial_writes(out: &Path) -> Result<()> {
    let root = out.join(CHECKPOINTS_DIR);
    if !root.is_dir() {
        return Ok(());
    }
    for entry in std::fs::read_dir(&root).map_err(|e| TrainError::io(&root, e))? {
        let entry = entry.map_err(|e| TrainError::io(&root, e))?;
        let name = entry.file_name().to_string_lossy().to_string();
        if avavla_fs::is_leftover_dir(&name, "step-") && entry.path().is_dir() {
            let p = entry.path();
            tracing::info!(
                "removing the leftover of an interrupted write: {}",
                p.display()
            );
            std::fs::remove_dir_all(&p).map_err(|e| TrainError::io(&p, e))?;
        }
    }
    Ok(())
}

/// The checkpoint to resume from: the folder `latest` names, or (when `latest` is missing
/// or names a folder that is gone) the highest-numbered step folder; `None` when there is
/// none.
pub fn latest(out: &Path) -> Result<Option<PathBuf>> {
    let root = out.join(CHECKPOINTS_DIR);
    let latest = root.join(LATEST_FILE);
    if latest.is_file() {
        let name = std::fs::read_to_string(&latest).map_err(|e| TrainError::io(&latest, e))?;
        let dir = root.join(name.trim());
        if step_of(name.trim()).is_some() && dir.is_dir() {
            return Ok(Some(dir));
        }
        tracing::warn!(
            "{} names {:?}, which is not a checkpoint folder; using the newest one",
            latest.display(),
            name.trim()
        );
    }
    Ok(list_steps(&root)?
        .into_iter()
        .max_by_key(|(s, _)| *s)
        .map(|(_, p)| p))
}

/// A training checkpoint read back.
pub struct Restored {
    pub store: ParamStore,
    pub optimizer_tensors: HashMap<String, Tensor>,
    pub state: TrainerState,
    pub stats: DatasetStatistics,
    /// The grounding head's tensors, when the checkpoint has them.
    pub grounding: Option<HashMap<String, Tensor>>,
}

/// Reads a training checkpoint folder; every missing or unreadable file is an error that
/// names it.
pub fn restore(dir: &Path, device: &Device) -> Result<Restored> {
    let state_path = dir.join(TRAINER_STATE_FILE);
    if !state_path.is_file() {
        return Err(TrainError::checkpoint(
            dir,
            format!("missing {TRAINER_STATE_FILE}: not a training checkpoint"),
        ));
    }
    let state = TrainerState::load(&state_path)?;
    let store = ParamStore::from_checkpoint_dir(dir, device)?;
    let optimizer_tensors = load_safetensors(&dir.join(OPTIMIZER_FILE), device)?;
    let stats = DatasetStatistics::load(dir.join(STATISTICS_FILE))?;
    let head = dir.join(grounding::HEAD_FILE);
    let grounding = head
        .is_file()
        .then(|| load_safetensors(&head, device))
        .transpose()?;
    Ok(Restored {
        store,
        optimizer_tensors,
        state,
        stats,
        grounding,
    })
}

/// Writes `OUT/final/`: the merged model (a plain checkpoint) and its statistics.
pub fn write_final(out: &Path, store: &ParamStore, stats: &DatasetStatistics) -> Result<PathBuf> {
    let dir = out.join(FINAL_DIR);
    let tensors = store.merged_tensors()?;
    avavla_fs::write_dir(&dir, |tmp| -> Result<()> {
        write_checkpoint_files(tmp, store.config(), &tensors, store.tokenizer())?;
        stats.save(tmp.join(STATISTICS_FILE))?;
        Ok(())
    })?;
    Ok(dir)
}

/// Turns a LoRA training checkpoint into a plain model checkpoint at `out_dir` (config,
/// merged weights, tokenizer, and `dataset_statistics.json` when the source has one),
/// loadable by `VlaModel::load`. Written atomically.
pub fn merge(checkpoint_dir: &Path, out_dir: &Path) -> Result<()> {
    let adapter = AdapterConfig::load(checkpoint_dir)?.ok_or_else(|| {
        TrainError::checkpoint(
            checkpoint_dir,
            format!("no {ADAPTER_CONFIG_FILE}: not a LoRA checkpoint (nothing to merge)"),
        )
    })?;
    let (cfg, tokenizer) = read_config_and_tokenizer(checkpoint_dir)?;
    let weights = checkpoint_dir.join(WEIGHTS_FILE);
    let tensors = candle_core::safetensors::load(&weights, &Device::Cpu).map_err(|e| {
        TrainError::checkpoint(&weights, format!("not a readable safetensors file: {e}"))
    })?;
    let merged = merge_tensors(tensors, adapter.scale(), checkpoint_dir)?;
    check_parameters(&cfg, &merged, &weights)?;
    let stats = checkpoint_dir.join(STATISTICS_FILE);
    avavla_fs::write_dir(out_dir, |tmp| {
        write_checkpoint_files(tmp, &cfg, &merged, &tokenizer)?;
        if stats.exists() {
            let to = tmp.join(STATISTICS_FILE);
            std::fs::copy(&stats, &to).map_err(|e| TrainError::io(to, e))?;
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::TrainConfig;
    use crate::params::initial_parameters;
    use avavla_data::{FeatureStats, UnnormStatistics};
    use std::collections::BTreeMap;

    fn snapshot_parts(cfg: &TrainConfig) -> (ParamStore, Optimizer, DatasetStatistics) {
        let dev = Device::Cpu;
        let (model_cfg, tok, params) =
            initial_parameters(cfg, &["pick up the red block".to_string()], &dev).unwrap();
        let store = ParamStore::new(model_cfg, tok, params, &cfg.lora, None, 0, &dev).unwrap();
        let feature = |dim| FeatureStats::compute(&vec![0.5f32; 2 * dim], dim, None).unwrap();
        let stats = DatasetStatistics(BTreeMap::from([(
            "k".to_string(),
            UnnormStatistics {
                action: feature(7),
                proprio: feature(8),
                num_transitions: 2,
                num_trajectories: 1,
            },
        )]));
        (store, Optimizer::new(cfg), stats)
    }

    fn state(cfg: &TrainConfig, step: usize) -> TrainerState {
        TrainerState {
            format: STATE_FORMAT,
            step,
            total_steps: cfg.steps,
            config_hash: cfg.config_hash(),
            config: cfg.resume_identity(),
            seed: 0,
            micro_batches: step as u64,
            dataset: DatasetFingerprint {
                episodes: 1,
                frames: 2,
                tasks: 1,
                windows_per_epoch: 1,
            },
            unnorm_key: "k".to_string(),
        }
    }

    #[test]
    fn a_failed_write_leaves_the_previous_checkpoint_in_charge() {
        let tmp = tempfile::tempdir().unwrap();
        let out = tmp.path();
        let cfg = TrainConfig::for_preset("tiny", 10, 1);
        let (store, opt, stats) = snapshot_parts(&cfg);
        let first = state(&cfg, 1);
        let snapshot = Snapshot {
            store: &store,
            optimizer: &opt,
            state: &first,
            stats: &stats,
            grounding: None,
        };
        save(out, &snapshot, 3).unwrap();

        // The real writer fills the folder completely, then the write fails before the
        // rename (a full disk at the last file, a signal...).
        let second = state(&cfg, 2);
        let snapshot = Snapshot {
            state: &second,
            ..snapshot
        };
        let err = avavla_fs::write_dir(&step_dir(out, 2), |tmp| {
            write_snapshot_files(tmp, &snapshot)?;
            Err(TrainError::checkpoint(tmp, "simulated failure"))
        })
        .unwrap_err();
        assert!(err.to_string().contains("simulated failure"), "{err}");
        assert!(!step_dir(out, 2).exists());
        let names: Vec<String> = std::fs::read_dir(out.join(CHECKPOINTS_DIR))
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
            .collect();
        assert!(
            names.iter().all(|n| !n.starts_with('.')),
            "leftovers: {names:?}"
        );
        assert_eq!(latest(out).unwrap(), Some(step_dir(out, 1)));
        let restored = restore(&step_dir(out, 1), &Device::Cpu).unwrap();
        assert_eq!(restored.state, first);

        // `latest` naming a folder that is gone falls back to the newest one there is.
        std::fs::write(out.join(CHECKPOINTS_DIR).join(LATEST_FILE), "step-000009\n").unwrap();
        assert_eq!(latest(out).unwrap(), Some(step_dir(out, 1)));

        // A folder without trainer_state.json is not resumable, and says so.
        std::fs::remove_file(step_dir(out, 1).join(TRAINER_STATE_FILE)).unwrap();
        let Err(err) = restore(&step_dir(out, 1), &Device::Cpu) else {
            panic!("a folder without {TRAINER_STATE_FILE} was restored");
        };
        assert!(err.to_string().contains(TRAINER_STATE_FILE), "{err}");
    }
}
