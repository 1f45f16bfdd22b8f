//! The training metrics: one record per log interval (`metrics.jsonl`, one JSON object a
//! line), the running sums a record is the mean of, and the progress bar's line.
//!
//! After a resume the lines past the checkpoint's step are dropped, so the file has no
//! duplicates.

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainError};
use crate::loss::StepValues;

pub const METRICS_FILE: &str = "metrics.jsonl";

/// One line of `metrics.jsonl` (and what the per-step callback receives).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    /// Optimiser steps completed.
    pub step: usize,
    /// L_total = sum_t (L^t + lambda L_omega^t), batch-mean.
    pub loss: f64,
    /// L^t, mean over the window's steps.
    pub l1: f64,
    /// L_omega^t, mean over the window's steps (AVA only).
    pub l_omega: Option<f64>,
    /// Mean omega over tokens, items and steps (AVA only).
    pub omega_mean: Option<f64>,
    /// The grounding loss, mean over the window's steps (when the run trains it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grounding: Option<f64>,
    /// L_follow^t (`loss` module), mean over the window's steps (when the run trains it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub l_follow: Option<f64>,
    /// g = tanh(a) of the AVA module's modulation gate after the step (with `ava.gate`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ava_gate: Option<f64>,
    pub lr: f64,
    pub tau: f64,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    pub steps_per_s: f64,
}

/// Per-step totals of one optimiser step, and their running sums over a log interval.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Sums {
    pub n: usize,
    pub loss: f64,
    pub l1: f64,
    pub l_omega: f64,
    pub omega_mean: f64,
    pub grounding: Option<f64>,
    pub l_follow: Option<f64>,
    pub grad_norm: f64,
}

/// The sum of two optional terms (absent when both are).
fn add_optional(a: Option<f64>, b: Option<f64>) -> Option<f64> {
    match (a, b) {
        (None, None) => None,
        (a, b) => Some(a.unwrap_or(0.0) + b.unwrap_or(0.0)),
    }
}

impl Sums {
    /// The sums of one optimiser step, before its first micro-batch.
    pub fn one_step() -> Self {
        Sums {
            n: 1,
            ..Sums::default()
        }
    }

    pub fn add(&mut self, other: &Sums) {
        self.n += other.n;
        self.loss += other.loss;
        self.l1 += other.l1;
        self.l_omega += other.l_omega;
        self.omega_mean += other.omega_mean;
        self.grounding = add_optional(self.grounding, other.grounding);
        self.l_follow = add_optional(self.l_follow, other.l_follow);
        self.grad_norm += other.grad_norm;
    }

    /// Adds one window's step values (a micro-batch), each micro-batch weighted
    /// 1 / grad_accum.
    pub fn add_window(&mut self, values: &[StepValues], accum: f64) {
        let t = values.len().max(1) as f64;
        self.loss += values.iter().map(|v| v.total).sum::<f64>() / accum;
        self.l1 += values.iter().map(|v| v.l1).sum::<f64>() / t / accum;
        self.l_omega += values.iter().filter_map(|v| v.l_omega).sum::<f64>() / t / accum;
        self.omega_mean += values.iter().filter_map(|v| v.omega_mean).sum::<f64>() / t / accum;
        // An optional term's mean over the window's steps, when any step has it.
        let mean = |term: fn(&StepValues) -> Option<f64>| {
            let mut present = values.iter().filter_map(term).peekable();
            present.peek()?;
            Some(present.sum::<f64>() / t / accum)
        };
        self.grounding = add_optional(self.grounding, mean(|v| v.grounding));
        self.l_follow = add_optional(self.l_follow, mean(|v| v.l_follow));
    }

    pub fn metrics(&self, step: usize, lr: f64, tau: f64, ava: bool, steps_per_s: f64) -> Metrics {
        let n = self.n.max(1) as f64;
        Metrics {
            step,
            loss: self.loss / n,
            l1: self.l1 / n,
            l_omega: ava.then_some(self.l_omega / n),
            omega_mean: ava.then_some(self.omega_mean / n),
            grounding: self.grounding.map(|g| g / n),
            l_follow: self.l_follow.map(|f| f / n),
            ava_gate: None,
            lr,
            tau,
            grad_norm: self.grad_norm / n,
            steps_per_s,
        }
    }
}

/// `OUT/metrics.jsonl` while a run appends to it, with the records it holds.
pub(crate) struct MetricsLog {
    pub path: PathBuf,
    file: File,
    /// Every record of the file, the ones of earlier invocations first.
    pub history: Vec<Metrics>,
}

impl MetricsLog {
    /// Opens the log of the run in `out_dir` for appending, keeping only the records up to
    /// step `start` (where a resumed run continues).
    pub fn open(out_dir: &Path, start: usize) -> Result<Self> {
        let path = out_dir.join(METRICS_FILE);
        let mut history = read_metrics(&path)?;
        history.retain(|m| m.step <= start);
        rewrite_metrics(&path, &history)?;
        let file = std::fs::OpenOptions::new()
            .append(true)
            .open(&path)
            .map_err(|e| TrainError::io(&path, e))?;
        Ok(MetricsLog {
            path,
            file,
            history,
        })
    }

    pub fn append(&mut self, m: Metrics) -> Result<()> {
        let line = serde_json::to_string(&m).expect("metrics serialise");
        writeln!(self.file, "{line}").map_err(|e| TrainError::io(&self.path, e))?;
        self.history.push(m);
        Ok(())
    }
}

/// The records of a metrics file (none when it does not exist).
pub fn read_metrics(path: &Path) -> Result<Vec<Metrics>> {
    if !path.exists() {
        return Ok(Vec::new());
    }
    let text = std::fs::read_to_string(path).map_err(|e| TrainError::io(path, e))?;
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| serde_json::from_str(l).map_err(|e| avavla_fs::FsError::json(path, e).into()))
        .collect()
}

fn rewrite_metrics(path: &Path, records: &[Metrics]) -> Result<()> {
    let mut text = String::new();
    for m in records {
        text.push_str(&serde_json::to_string(m).expect("metrics serialise"));
        text.push('\n');
    }
    std::fs::write(path, text).map_err(|e| TrainError::io(path, e))
}

/// The progress bar's message for one step's metrics.
pub(crate) fn progress_message(m: &Metrics) -> String {
    let mut s = format!("loss {:.4} | L1 {:.4}", m.loss, m.l1);
    if let (Some(lo), Some(om)) = (m.l_omega, m.omega_mean) {
        s.push_str(&format!(" | Lω {lo:.4} | ω̄ {om:.3}"));
    }
    s.push_str(&format!(
        " | lr {:.2e} | {:.2} steps/s",
        m.lr, m.steps_per_s
    ));
    s
}
