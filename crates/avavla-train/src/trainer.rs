//! The training loop: set-up (fresh or resumed), the optimiser steps, metrics, progress,
//! checkpoints, the final model and the curves.
//!
//! One optimiser step (0-based `step`):
//! 1. lr and tau from their schedules at `step`; the `Vla` is rebuilt from the parameter
//!    store (LoRA's merged weights are evaluated at build time).
//! 2. For each of `grad_accum` micro-batches `i = step * grad_accum + k`: the windows of
//!    micro-batch `i` (a pure function of seed and `i`), the truncated-BPTT unroll, and
//!    one backward pass per gradient segment of `L_total / grad_accum`, summed into one
//!    gradient per trained parameter.
//! 3. Global-norm clipping, then the optimiser step (AdamW, or Muon for the hidden weight
//!    matrices and AdamW for the rest).
//!
//! Everything that decides a step is a function of (config, step, parameters, moments),
//! so resuming from a checkpoint reproduces the uninterrupted run bit for bit on the same
//! machine. Metrics lines are means over the steps since the previous line; after a
//! resume the lines past the checkpoint's step are dropped so the file has no duplicates.

use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use avavla_data::{Dataset, DatasetStatistics};
use candle_core::backprop::GradStore;
use candle_core::{Device, Tensor, Var};
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};

use crate::batch::{Batcher, PreparedData};
use crate::checkpoint::{self, DatasetFingerprint, Snapshot, TrainerState, STATE_FORMAT};
use crate::config::TrainConfig;
use crate::error::{Result, TrainError};
use crate::grounding::{self, GroundingHead};
use crate::loss::{run_window, LossOptions, StepValues};
use crate::optim::{clip_grad_norm, LrSchedule, Optimizer};
use crate::params::{initial_parameters, ParamStore};
use crate::plot;

pub const METRICS_FILE: &str = "metrics.jsonl";
pub const CURVES_FILE: &str = "training_curves.png";
pub const CONFIG_COPY_FILE: &str = "train_config.toml";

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
    pub lr: f64,
    pub tau: f64,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    pub steps_per_s: f64,
}

/// How [`train_dataset`] runs, besides the config.
#[derive(Debug, Clone, Default)]
pub struct TrainOptions {
    /// Continue from the newest checkpoint in the output folder (a fresh start when there
    /// is none).
    pub resume: bool,
    /// No progress bar and no summary line.
    pub quiet: bool,
    /// Stop (with a checkpoint) once this many steps are done, before `steps`; the run
    /// can be continued with `resume`.
    pub stop_at: Option<usize>,
}

#[derive(Debug, Clone)]
pub struct TrainSummary {
    /// L_total of the last step of this invocation (of the last logged interval when the
    /// run was already complete).
    pub final_loss: f64,
    pub final_l1: f64,
    /// Optimiser steps completed in total.
    pub steps: usize,
    /// Optimiser steps run by this invocation.
    pub steps_run: usize,
    pub wall_time: Duration,
    /// The newest training checkpoint.
    pub checkpoint: PathBuf,
    /// `OUT/final`, when the run reached `steps`.
    pub final_dir: Option<PathBuf>,
    pub metrics: PathBuf,
    /// The curves PNG, unless drawing failed (a warning is logged then).
    pub curves: Option<PathBuf>,
    pub trained_parameters: usize,
    pub total_parameters: usize,
}

/// Opens the dataset at `data_dir` with the config's feature map and trains on it.
pub fn train(
    cfg: &TrainConfig,
    data_dir: &Path,
    out_dir: &Path,
    resume: bool,
) -> Result<TrainSummary> {
    let dataset = Dataset::open(data_dir, &cfg.data.features)?;
    let opts = TrainOptions {
        resume,
        ..TrainOptions::default()
    };
    train_dataset(cfg, &dataset, out_dir, &opts, None)
}

/// Per-step totals of one optimiser step, and their running sums over a log interval.
#[derive(Debug, Clone, Copy, Default)]
struct Sums {
    n: usize,
    loss: f64,
    l1: f64,
    l_omega: f64,
    omega_mean: f64,
    grounding: Option<f64>,
    grad_norm: f64,
}

impl Sums {
    fn add(&mut self, other: &Sums) {
        self.n += other.n;
        self.loss += other.loss;
        self.l1 += other.l1;
        self.l_omega += other.l_omega;
        self.omega_mean += other.omega_mean;
        self.grounding = match (self.grounding, other.grounding) {
            (None, None) => None,
            (a, b) => Some(a.unwrap_or(0.0) + b.unwrap_or(0.0)),
        };
        self.grad_norm += other.grad_norm;
    }

    fn metrics(&self, step: usize, lr: f64, tau: f64, ava: bool, steps_per_s: f64) -> Metrics {
        let n = self.n.max(1) as f64;
        Metrics {
            step,
            loss: self.loss / n,
            l1: self.l1 / n,
            l_omega: ava.then_some(self.l_omega / n),
            omega_mean: ava.then_some(self.omega_mean / n),
            grounding: self.grounding.map(|g| g / n),
            lr,
            tau,
            grad_norm: self.grad_norm / n,
            steps_per_s,
        }
    }
}

/// Trains on an opened dataset (see the module docs). `on_step` is called after every
/// optimiser step with that step's metrics (for a caller's own progress display).
pub fn train_dataset(
    cfg: &TrainConfig,
    dataset: &Dataset,
    out_dir: &Path,
    opts: &TrainOptions,
    mut on_step: Option<&mut dyn FnMut(&Metrics)>,
) -> Result<TrainSummary> {
    let started = Instant::now();
    let device = Device::Cpu;
    std::fs::create_dir_all(out_dir).map_err(|e| TrainError::io(out_dir, e))?;
    checkpoint::remove_partial_writes(out_dir)?;
    if !opts.resume && checkpoint::has_checkpoints(out_dir)? {
        return Err(TrainError::checkpoint(
            out_dir.join(checkpoint::CHECKPOINTS_DIR),
            "already holds checkpoints: resume the run or use a new output folder",
        ));
    }
    let unnorm_key = cfg.data.unnorm_key.clone().unwrap_or_else(|| {
        dataset.root.file_name().map_or_else(
            || "dataset".to_string(),
            |n| n.to_string_lossy().to_string(),
        )
    });
    let resume_from = if opts.resume {
        let found = checkpoint::latest(out_dir)?;
        if found.is_none() {
            tracing::warn!(
                "no checkpoint in {}: starting from scratch",
                out_dir.display()
            );
        }
        found
    } else {
        None
    };

    let Begin {
        store,
        stats,
        mut optimizer,
        start,
        saved,
        grounding,
    } = begin(
        cfg,
        dataset,
        out_dir,
        resume_from.as_deref(),
        &unnorm_key,
        &device,
    )?;
    let prepared = PreparedData::new(
        dataset,
        store.config(),
        store.tokenizer(),
        stats.get(&unnorm_key)?.clone(),
        cfg.grounding.as_ref(),
        &device,
    )?;
    let trained = trained_vars(&store, grounding.as_ref());
    let model = Trained {
        store: &store,
        grounding: grounding.as_ref(),
        vars: &trained,
    };
    let mut batcher = prepared.batcher(cfg.window, &cfg.data, cfg.seed)?;
    let fingerprint = DatasetFingerprint {
        episodes: dataset.episodes.len(),
        frames: dataset.num_frames(),
        tasks: dataset.tasks.len(),
        windows_per_epoch: batcher.windows_per_epoch(),
    };
    if let (Some(dir), Some(saved)) = (&resume_from, &saved) {
        if saved.dataset != fingerprint || saved.unnorm_key != unnorm_key {
            return Err(TrainError::checkpoint(
                dir,
                format!(
                    "trained on another dataset ({:?}, unnorm_key {:?}); this one is {:?}, {:?}",
                    saved.dataset, saved.unnorm_key, fingerprint, unnorm_key
                ),
            ));
        }
    }

    let metrics_path = out_dir.join(METRICS_FILE);
    let mut history = read_metrics(&metrics_path)?;
    history.retain(|m| m.step <= start);
    rewrite_metrics(&metrics_path, &history)?;
    let mut metrics_file = std::fs::OpenOptions::new()
        .append(true)
        .open(&metrics_path)
        .map_err(|e| TrainError::io(&metrics_path, e))?;

    let use_ava = store.config().use_ava;
    let (trained_parameters, total_parameters) = store.counts();
    let end = opts
        .stop_at
        .map_or(cfg.steps, |s| s.clamp(start, cfg.steps));
    let bar = progress_bar(cfg.steps, start, opts.quiet);
    tracing::info!(
        "training {} ({} of {} parameters trained) on {} windows, steps {start}..{end}",
        store.config().name,
        trained_parameters,
        total_parameters,
        fingerprint.windows_per_epoch
    );

    let schedule = LrSchedule::new(cfg);
    let mut interval = Sums::default();
    let mut interval_start = Instant::now();
    let mut last = None;
    let mut newest_checkpoint = resume_from.clone();
    for step in start..end {
        let step_started = Instant::now();
        let lr = schedule.at(step);
        let tau = cfg.tau_at(step);
        let sums = optimiser_step(cfg, &model, &mut optimizer, &mut batcher, step, lr, tau)?;
        let done = step + 1;

        let step_metrics = sums.metrics(
            done,
            lr,
            tau,
            use_ava,
            1.0 / step_started.elapsed().as_secs_f64(),
        );
        if let Some(cb) = on_step.as_mut() {
            cb(&step_metrics);
        }
        bar.set_position(done as u64);
        bar.set_message(progress_message(&step_metrics));
        interval.add(&sums);
        if done.is_multiple_of(cfg.log_every) || done == end {
            let rate = interval.n as f64 / interval_start.elapsed().as_secs_f64();
            let m = interval.metrics(done, lr, tau, use_ava, rate);
            let line = serde_json::to_string(&m).expect("metrics serialise");
            writeln!(metrics_file, "{line}").map_err(|e| TrainError::io(&metrics_path, e))?;
            history.push(m);
            interval = Sums::default();
            interval_start = Instant::now();
        }
        last = Some(step_metrics);

        let periodic = cfg.checkpoint_every > 0 && done.is_multiple_of(cfg.checkpoint_every);
        if periodic || done == end {
            let state = TrainerState {
                format: STATE_FORMAT,
                step: done,
                total_steps: cfg.steps,
                config_hash: cfg.config_hash(),
                config: cfg.resume_identity(),
                seed: cfg.seed,
                micro_batches: (done * cfg.grad_accum) as u64,
                dataset: fingerprint.clone(),
                unnorm_key: unnorm_key.clone(),
            };
            let snapshot = Snapshot {
                store: &store,
                optimizer: &optimizer,
                state: &state,
                stats: &stats,
                grounding: grounding.as_ref(),
            };
            let dir = checkpoint::save(out_dir, &snapshot, cfg.keep_last)?;
            tracing::info!("checkpoint {}", dir.display());
            newest_checkpoint = Some(dir);
        }
    }
    bar.finish_and_clear();

    let final_dir = if end == cfg.steps {
        Some(checkpoint::write_final(out_dir, &store, &stats)?)
    } else {
        None
    };
    let curves_path = out_dir.join(CURVES_FILE);
    let curves = match plot::training_curves(&history, &store.config().name, &curves_path) {
        Ok(()) => Some(curves_path),
        Err(e) => {
            tracing::warn!("could not draw {}: {e}", curves_path.display());
            None
        }
    };
    let (final_loss, final_l1) = match (&last, history.last()) {
        (Some(m), _) | (None, Some(m)) => (m.loss, m.l1),
        (None, None) => (f64::NAN, f64::NAN),
    };
    let summary = TrainSummary {
        final_loss,
        final_l1,
        steps: end,
        steps_run: end - start,
        wall_time: started.elapsed(),
        checkpoint: newest_checkpoint.ok_or_else(|| {
            TrainError::checkpoint(out_dir, "no step was run and no checkpoint exists")
        })?,
        final_dir,
        metrics: metrics_path,
        curves,
        trained_parameters,
        total_parameters,
    };
    if !opts.quiet {
        println!(
            "trained {} for {} steps ({} this run) in {:.1}s: loss {:.4}, L1 {:.4} -> {}",
            store.config().name,
            summary.steps,
            summary.steps_run,
            summary.wall_time.as_secs_f64(),
            summary.final_loss,
            summary.final_l1,
            summary
                .final_dir
                .as_ref()
                .unwrap_or(&summary.checkpoint)
                .display()
        );
    }
    Ok(summary)
}

/// Where a run starts: fresh parameters and statistics, or a checkpoint's.
struct Begin {
    store: ParamStore,
    stats: DatasetStatistics,
    optimizer: Optimizer,
    /// Optimiser steps already done.
    start: usize,
    /// The checkpoint's trainer state, when resuming.
    saved: Option<TrainerState>,
    /// The grounding loss's head, when the config asks for that loss.
    grounding: Option<GroundingHead>,
}

/// What one optimiser step trains: the model's parameters and the grounding head.
struct Trained<'a> {
    store: &'a ParamStore,
    grounding: Option<&'a GroundingHead>,
    /// Every trained variable of both, by name.
    vars: &'a BTreeMap<String, Var>,
}

fn trained_vars(store: &ParamStore, grounding: Option<&GroundingHead>) -> BTreeMap<String, Var> {
    let mut vars = store.trainable().clone();
    if let Some(head) = grounding {
        vars.extend(head.vars().clone());
    }
    vars
}

/// The grounding head of a run: fresh, or the one a resumed checkpoint saved. Its weight
/// stays with AdamW under Muon, like the action head's output layer.
fn grounding_head(
    cfg: &TrainConfig,
    hidden: usize,
    saved: Option<(&Path, &HashMap<String, Tensor>)>,
    optimizer: &mut Optimizer,
    device: &Device,
) -> Result<Option<GroundingHead>> {
    if cfg.grounding.is_none() {
        return Ok(None);
    }
    optimizer.keep_with_adamw(&format!("{}.weight", grounding::HEAD));
    let head = match saved {
        None => GroundingHead::zeros(hidden, device)?,
        Some((dir, tensors)) => GroundingHead::from_tensors(tensors, hidden)
            .map_err(|m| TrainError::checkpoint(dir.join(grounding::HEAD_FILE), m))?,
    };
    Ok(Some(head))
}

fn begin(
    cfg: &TrainConfig,
    dataset: &Dataset,
    out_dir: &Path,
    resume_from: Option<&Path>,
    unnorm_key: &str,
    device: &Device,
) -> Result<Begin> {
    let mut optimizer = Optimizer::new(cfg);
    if let Some(dir) = resume_from {
        let restored = checkpoint::restore(dir, device)?;
        check_resumable(cfg, &restored.state, dir)?;
        let hidden = restored.store.config().llm.hidden;
        let no_head = HashMap::new();
        let saved_head = restored.grounding.as_ref().unwrap_or(&no_head);
        let grounding =
            grounding_head(cfg, hidden, Some((dir, saved_head)), &mut optimizer, device)?;
        optimizer
            .restore(
                restored.state.step as u64,
                restored.optimizer_tensors,
                &trained_vars(&restored.store, grounding.as_ref()),
            )
            .map_err(|m| TrainError::checkpoint(dir.join(checkpoint::OPTIMIZER_FILE), m))?;
        return Ok(Begin {
            store: restored.store,
            stats: restored.stats,
            optimizer,
            start: restored.state.step,
            saved: Some(restored.state),
            grounding,
        });
    }
    let (model_cfg, tokenizer, params) = initial_parameters(cfg, &dataset.tasks, device)?;
    let hidden = model_cfg.llm.hidden;
    let store = ParamStore::new(
        model_cfg, tokenizer, params, &cfg.lora, None, cfg.seed, device,
    )?;
    let grounding = grounding_head(cfg, hidden, None, &mut optimizer, device)?;
    let stats = DatasetStatistics::from_dataset(dataset, unnorm_key, cfg.data.action_mask.clone())?;
    let copy = out_dir.join(CONFIG_COPY_FILE);
    std::fs::write(&copy, cfg.to_toml()).map_err(|e| TrainError::io(&copy, e))?;
    Ok(Begin {
        store,
        stats,
        optimizer,
        start: 0,
        saved: None,
        grounding,
    })
}

/// One optimiser step (see the module docs); returns the step's loss terms and gradient
/// norm.
fn optimiser_step(
    cfg: &TrainConfig,
    model: &Trained,
    optimizer: &mut Optimizer,
    batcher: &mut Batcher,
    step: usize,
    lr: f64,
    tau: f64,
) -> Result<Sums> {
    let loss_opts = LossOptions {
        tau,
        detach_after: cfg.detach_after,
        lambda_omega: cfg.lambda_omega,
        omega_target: cfg.omega_target,
        grounding_weight: cfg.grounding.as_ref().map_or(0.0, |g| g.weight),
    };
    let vla = model.store.build_vla()?;
    let mut grads = BTreeMap::new();
    let mut sums = Sums {
        n: 1,
        ..Sums::default()
    };
    let accum = cfg.grad_accum as f64;
    for k in 0..cfg.grad_accum {
        let index = (step * cfg.grad_accum + k) as u64;
        let refs = batcher.micro_batch(index, cfg.batch_size);
        let batch = batcher.load(&refs)?;
        let values = run_window(&vla, &batch, &loss_opts, model.grounding, |segment| {
            // No gradient crosses a segment boundary: back-propagate it now, free its graph.
            let mut total = segment[0].total.clone();
            for s in &segment[1..] {
                total = (total + &s.total)?;
            }
            let g = (total / accum)?.backward()?;
            accumulate(&mut grads, model.vars, &g)
        })?;
        add_window(&mut sums, &values, accum);
    }
    sums.grad_norm = clip_grad_norm(&mut grads, cfg.max_grad_norm)?;
    optimizer.step(model.vars, &grads, lr)?;
    Ok(sums)
}

/// Adds one window's step values (a micro-batch) to the step's sums, each micro-batch
/// weighted 1 / grad_accum.
fn add_window(sums: &mut Sums, values: &[StepValues], accum: f64) {
    let t = values.len().max(1) as f64;
    sums.loss += values.iter().map(|v| v.total).sum::<f64>() / accum;
    sums.l1 += values.iter().map(|v| v.l1).sum::<f64>() / t / accum;
    sums.l_omega += values.iter().filter_map(|v| v.l_omega).sum::<f64>() / t / accum;
    sums.omega_mean += values.iter().filter_map(|v| v.omega_mean).sum::<f64>() / t / accum;
    if values.iter().any(|v| v.grounding.is_some()) {
        let g = values.iter().filter_map(|v| v.grounding).sum::<f64>() / t / accum;
        sums.grounding = Some(sums.grounding.unwrap_or(0.0) + g);
    }
}

/// Adds the gradients of the trained parameters in `g` to `grads`.
fn accumulate(
    grads: &mut BTreeMap<String, Tensor>,
    params: &BTreeMap<String, Var>,
    g: &GradStore,
) -> Result<()> {
    for (name, var) in params {
        if let Some(grad) = g.get(var.as_tensor()) {
            match grads.get_mut(name) {
                Some(acc) => *acc = (&*acc + grad)?,
                None => {
                    grads.insert(name.clone(), grad.clone());
                }
            }
        }
    }
    Ok(())
}

/// A resumed run must have the same settings (bookkeeping keys aside).
fn check_resumable(cfg: &TrainConfig, state: &TrainerState, dir: &Path) -> Result<()> {
    if state.config_hash == cfg.config_hash() {
        return Ok(());
    }
    let now = cfg.resume_identity();
    let keys = |v: &serde_json::Value| -> Vec<String> {
        v.as_object()
            .map_or_else(Vec::new, |o| o.keys().cloned().collect())
    };
    let mut all = keys(&now);
    all.extend(keys(&state.config));
    all.sort();
    all.dedup();
    let changed: Vec<String> = all
        .into_iter()
        .filter(|k| now.get(k) != state.config.get(k))
        .collect();
    Err(TrainError::checkpoint(
        dir,
        format!(
            "was written by a run with other settings (changed: {}); resume with the same \
             config or start a new output folder",
            if changed.is_empty() {
                "unknown".to_string()
            } else {
                changed.join(", ")
            }
        ),
    ))
}

/// The records of a metrics file (none when it does not exist).
pub fn read_metrics(path: &Path) -> Result<Vec<Metrics>> {
    if !path.exists() {
        return Ok(Vec::new());
    }
    let text = std::fs::read_to_string(path).map_err(|e| TrainError::io(path, e))?;
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            serde_json::from_str(l).map_err(|source| TrainError::Json {
                path: path.to_path_buf(),
                source,
            })
        })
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

fn progress_bar(total: usize, start: usize, quiet: bool) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(total as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{bar:30.cyan/blue} {pos}/{len} {msg} [{elapsed_precise} < {eta_precise}]",
        )
        .expect("the template is valid"),
    );
    bar.set_position(start as u64);
    bar
}

fn progress_message(m: &Metrics) -> String {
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
