//! Normalisation statistics in OpenVLA's `dataset_statistics.json` layout, and the q01/q99
//! normalisation that OpenVLA-OFT (and so AVA-VLA) applies to actions and proprio.
//!
//! The file is `{ "<unnorm_key>": { "action": {mean, std, max, min, q01, q99, mask},
//! "proprio": {...}, "num_transitions": n, "num_trajectories": n } }`. Quantiles use
//! numpy's default (linear interpolation between order statistics, `h = (n - 1) q`) so
//! that statistics computed here match the released checkpoints' files bit for bit up to
//! float rounding; `std` is the population standard deviation (numpy's `ddof = 0`).
//! `mask[d] = false` leaves dimension `d` untouched in both directions (OpenVLA keeps the
//! gripper action, already in [-1, 1], that way). Files are saved atomically.
//!
//! The statistics a LeRobot dataset records about itself (`meta/stats.json` and the
//! per-episode `stats/...` columns of `meta/episodes`, written by the dataset writer) are
//! computed in [`crate::summary`], with the same quantiles.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::missing_or_io;
use crate::error::{DataError, Result};
use crate::lerobot::reader::Dataset;
pub use crate::summary::quantile_sorted;

/// The `1e-8` OpenVLA adds to `q99 - q01` so that constant dimensions do not divide by 0.
pub const NORM_EPS: f64 = 1e-8;

/// The statistics' file name, next to a trained checkpoint (OpenVLA's name).
pub const STATISTICS_FILE: &str = "dataset_statistics.json";

/// Statistics of one vector feature (`action` or `proprio`), one entry per dimension. The
/// normalisation reads `q01`, `q99` and `mask` only; `mean`, `std`, `max` and `min` are
/// recorded when computed here and may be absent from a file (empty then), as in the
/// OpenVLA-OFT files that carry only what its normalisation uses.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeatureStats {
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub mean: Vec<f64>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub std: Vec<f64>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub max: Vec<f64>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub min: Vec<f64>,
    pub q01: Vec<f64>,
    pub q99: Vec<f64>,
    /// True = normalise this dimension. Absent in a file means all true.
    #[serde(default)]
    pub mask: Vec<bool>,
}

/// The default action mask: normalise every dimension but the last (the gripper).
pub fn default_action_mask(dim: usize) -> Vec<bool> {
    (0..dim).map(|d| d + 1 < dim).collect()
}

impl FeatureStats {
    /// Statistics over `values`, `dim` numbers per row, rows back to back. `mask` defaults
    /// to all true. Non-finite values are an error (they would poison every statistic).
    pub fn compute(values: &[f32], dim: usize, mask: Option<Vec<bool>>) -> Result<FeatureStats> {
        let ctx = "statistics";
        if values.len().checked_rem(dim) != Some(0) {
            return Err(DataError::input(
                ctx,
                format!("{} values are not rows of {dim}", values.len()),
            ));
        }
        let rows = values.len() / dim;
        if rows == 0 {
            return Err(DataError::input(ctx, "no rows to compute statistics from"));
        }
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(DataError::input(
                ctx,
                format!(
                    "non-finite value {} at row {} dimension {}",
                    values[i],
                    i / dim,
                    i % dim
                ),
            ));
        }
        let mask = mask.unwrap_or_else(|| vec![true; dim]);
        if mask.len() != dim {
            return Err(DataError::input(
                ctx,
                format!("mask has {} entries, expected {dim}", mask.len()),
            ));
        }
        let mut s = FeatureStats {
            mean: Vec::with_capacity(dim),
            std: Vec::with_capacity(dim),
            max: Vec::with_capacity(dim),
            min: Vec::with_capacity(dim),
            q01: Vec::with_capacity(dim),
            q99: Vec::with_capacity(dim),
            mask,
        };
        let mut col = Vec::with_capacity(rows);
        for d in 0..dim {
            col.clear();
            col.extend(values.iter().skip(d).step_by(dim).map(|&v| v as f64));
            let mean = col.iter().sum::<f64>() / rows as f64;
            let var = col.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / rows as f64;
            col.sort_by(f64::total_cmp);
            s.mean.push(mean);
            s.std.push(var.sqrt());
            s.min.push(col[0]);
            s.max.push(col[rows - 1]);
            s.q01.push(quantile_sorted(&col, 0.01));
            s.q99.push(quantile_sorted(&col, 0.99));
        }
        Ok(s)
    }

    pub fn dim(&self) -> usize {
        self.q01.len()
    }

    /// Whether dimension `d` is normalised.
    pub fn normalised(&self, d: usize) -> bool {
        self.mask.get(d).copied().unwrap_or(true)
    }

    fn check_rows(&self, x: &[f32], what: &str) -> Result<()> {
        if x.len().checked_rem(self.dim()) != Some(0) {
            return Err(DataError::input(
                what,
                format!("{} values are not rows of {}", x.len(), self.dim()),
            ));
        }
        Ok(())
    }

    /// Applies `f(x, q01, q99)` in place, row by row, to the dimensions whose mask is true.
    fn map_masked(
        &self,
        x: &mut [f32],
        what: &str,
        f: impl Fn(f64, f64, f64) -> f64,
    ) -> Result<()> {
        self.check_rows(x, what)?;
        let dim = self.dim();
        for (i, v) in x.iter_mut().enumerate() {
            let d = i % dim;
            if self.normalised(d) {
                *v = f(*v as f64, self.q01[d], self.q99[d]) as f32;
            }
        }
        Ok(())
    }

    /// In place, row by row: `2 (x - q01) / (q99 - q01 + 1e-8) - 1`, clipped to [-1, 1],
    /// where the mask is true.
    pub fn normalize(&self, x: &mut [f32]) -> Result<()> {
        self.map_masked(x, "normalize", |v, lo, hi| {
            (2.0 * (v - lo) / (hi - lo + NORM_EPS) - 1.0).clamp(-1.0, 1.0)
        })
    }

    /// In place, the inverse: `(x + 1) / 2 (q99 - q01 + 1e-8) + q01` where the mask is true.
    pub fn unnormalize(&self, x: &mut [f32]) -> Result<()> {
        self.map_masked(x, "unnormalize", |v, lo, hi| {
            (v + 1.0) / 2.0 * (hi - lo + NORM_EPS) + lo
        })
    }

    fn validate(&mut self, path: &Path, field: &str) -> Result<()> {
        let dim = self.q01.len();
        let optional = [
            ("mean", self.mean.len()),
            ("std", self.std.len()),
            ("max", self.max.len()),
            ("min", self.min.len()),
        ];
        let present = optional.into_iter().filter(|&(_, len)| len > 0);
        for (name, len) in std::iter::once(("q99", self.q99.len())).chain(present) {
            if len != dim {
                return Err(DataError::invalid(
                    path,
                    format!("{field}.{name}"),
                    format!("{dim} entries (as q01)"),
                    len.to_string(),
                ));
            }
        }
        if self.mask.is_empty() {
            self.mask = vec![true; dim];
        } else if self.mask.len() != dim {
            return Err(DataError::invalid(
                path,
                format!("{field}.mask"),
                format!("{dim} entries (as q01)"),
                self.mask.len().to_string(),
            ));
        }
        Ok(())
    }
}

/// The statistics of one dataset (one `unnorm_key`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct UnnormStatistics {
    pub action: FeatureStats,
    pub proprio: FeatureStats,
    /// Frames and episodes the statistics were computed over (0 where a file does not say:
    /// nothing reads them).
    #[serde(default)]
    pub num_transitions: u64,
    #[serde(default)]
    pub num_trajectories: u64,
}

/// `dataset_statistics.json`: statistics per `unnorm_key`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(transparent)]
pub struct DatasetStatistics(pub BTreeMap<String, UnnormStatistics>);

impl DatasetStatistics {
    /// Statistics of every frame of `dataset` under `unnorm_key`. `action_mask` defaults to
    /// [`default_action_mask`]; proprio is normalised in every dimension.
    pub fn from_dataset(
        dataset: &Dataset,
        unnorm_key: &str,
        action_mask: Option<Vec<bool>>,
    ) -> Result<Self> {
        let mut actions = Vec::with_capacity(dataset.num_frames() * dataset.action_dim);
        let mut states = Vec::with_capacity(dataset.num_frames() * dataset.state_dim);
        for e in &dataset.episodes {
            actions.extend_from_slice(&e.actions);
            states.extend_from_slice(&e.states);
        }
        let mask = action_mask.unwrap_or_else(|| default_action_mask(dataset.action_dim));
        let entry = UnnormStatistics {
            action: FeatureStats::compute(&actions, dataset.action_dim, Some(mask))?,
            proprio: FeatureStats::compute(&states, dataset.state_dim, None)?,
            num_transitions: dataset.num_frames() as u64,
            num_trajectories: dataset.episodes.len() as u64,
        };
        Ok(DatasetStatistics(BTreeMap::from([(
            unnorm_key.to_string(),
            entry,
        )])))
    }

    /// The entry of `unnorm_key`; the error lists the keys there are.
    pub fn get(&self, unnorm_key: &str) -> Result<&UnnormStatistics> {
        self.0.get(unnorm_key).ok_or_else(|| {
            DataError::input(
                "dataset statistics",
                format!(
                    "no unnorm_key \"{unnorm_key}\" (keys: {})",
                    self.0.keys().cloned().collect::<Vec<_>>().join(", ")
                ),
            )
        })
    }

    /// The entry a policy runs with: `key` when given, else the file's only entry (the one
    /// place that chooses, for eval and serve); the error names the keys there are.
    pub fn select(&self, key: Option<&str>) -> Result<&UnnormStatistics> {
        let keys = || self.0.keys().cloned().collect::<Vec<_>>().join(", ");
        match key {
            Some(k) => self.0.get(k).ok_or_else(|| {
                DataError::input(
                    "--unnorm-key",
                    format!("{k:?} is not in {STATISTICS_FILE} (keys: {})", keys()),
                )
            }),
            None if self.0.len() == 1 => Ok(self.0.values().next().expect("one entry")),
            None => Err(DataError::input(
                "--unnorm-key",
                format!(
                    "{STATISTICS_FILE} has {} entries ({}); choose one with --unnorm-key",
                    self.0.len(),
                    keys()
                ),
            )),
        }
    }

    /// Reads a `dataset_statistics.json` (OpenVLA's or ours) and checks its lengths.
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let text =
            std::fs::read_to_string(path).map_err(missing_or_io(path, "dataset statistics"))?;
        let stats = serde_json::from_str(&text).map_err(|e| DataError::json(path, e))?;
        Self::validated(stats, path, "")
    }

    /// The statistics a checkpoint directory carries and the file they came from: its
    /// `dataset_statistics.json`, else (as OpenVLA-OFT's `get_vla` falls back to
    /// `vla.norm_stats`) the `norm_stats` of its HF `config.json`; `None` when it has
    /// neither (a `config.json` without `norm_stats`, or no `config.json`).
    pub fn for_checkpoint(dir: &Path) -> Result<Option<(Self, PathBuf)>> {
        let path = dir.join(STATISTICS_FILE);
        if path.exists() {
            return Ok(Some((Self::load(&path)?, path)));
        }
        let config = dir.join("config.json");
        if !config.is_file() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&config).map_err(missing_or_io(&config, "config"))?;
        let mut doc: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| DataError::json(&config, e))?;
        let Some(norm_stats) = doc.get_mut("norm_stats").map(serde_json::Value::take) else {
            return Ok(None);
        };
        let stats = serde_json::from_value(norm_stats).map_err(|e| {
            DataError::invalid(
                &config,
                "norm_stats",
                "OpenVLA's statistics layout",
                e.to_string(),
            )
        })?;
        Ok(Some((
            Self::validated(stats, &config, "norm_stats.")?,
            config,
        )))
    }

    /// `stats` with every entry's lengths checked; errors name `path` and `prefix` + key.
    fn validated(mut stats: Self, path: &Path, prefix: &str) -> Result<Self> {
        for (key, entry) in &mut stats.0 {
            entry
                .action
                .validate(path, &format!("{prefix}{key}.action"))?;
            entry
                .proprio
                .validate(path, &format!("{prefix}{key}.proprio"))?;
        }
        Ok(stats)
    }

    /// Writes the file atomically (temporary sibling, then rename).
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        Ok(avavla_fs::write_json(path.as_ref(), self)?)
    }
}
