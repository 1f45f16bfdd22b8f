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
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use avavla_data::{Dataset, DatasetStatistics};
use avavla_model::vla::{PruneRule, Pruning, AVA_PREFIX};
use candle_core::backprop::GradStore;
use candle_core::{Device, Tensor, Var};
use indicatif::{ProgressBar, ProgressStyle};

use crate::batch::{Batcher, PreparedData};
use crate::checkpoint::{self, DatasetFingerprint, Snapshot, TrainerState, STATE_FORMAT};
use crate::config::TrainConfig;
use crate::error::{Result, TrainError};
use crate::frames::FrameStats;
use crate::grounding::{self, GroundingHead};
use crate::loss::{run_window, LossOptions};
use crate::metrics::{progress_message, Metrics, MetricsLog, Sums};
use crate::optim::{clip_grad_norm, LrSchedule, Optimizer};
use crate::params::{initial_parameters, ParamStore};
use crate::plot;

pub const CURVES_FILE: &str = "training_curves.png";
pub const CONFIG_COPY_FILE: &str = "train_config.toml";

/// How [`train_dataset`] runs, besides the config.
#[derive(Debug, Clone)]
pub struct TrainOptions {
    /// Continue from the newest checkpoint in the output folder (a fresh start when there
    /// is none).
    pub resume: bool,
    /// No progress bar and no summary line.
    pub quiet: bool,
    /// Stop (with a checkpoint) once this many steps are done, before `steps`; the run
    /// can be continued with `resume`.
    pub stop_at: Option<usize>,
    /// Where the parameters and the batches live (the CPU by default).
    pub device: Device,
}

impl Default for TrainOptions {
    fn default() -> Self {
        TrainOptions {
            resume: false,
            quiet: false,
            stop_at: None,
            device: Device::Cpu,
        }
    }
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
    /// What the frame store decoded against what the steps consumed.
    pub frames: FrameStats,
    pub trained_parameters: usize,
    pub total_parameters: usize,
}

/// Opens the dataset at `data_dir` with the config's feature map and trains on it.
pub fn train(
    cfg: &TrainConfig,
    data_dir: &Path,
    out_dir: &Path,
    opts: &TrainOptions,
) -> Result<TrainSummary> {
    let dataset = Dataset::open(data_dir, &cfg.data.features)?;
    train_dataset(cfg, &dataset, out_dir, opts, None)
}

/// Trains on an opened dataset (see the module docs). `on_step` is called after every
/// optimiser step with that step's metrics (for a caller's own progress display).
pub fn train_dataset(
    cfg: &TrainConfig,
    dataset: &Dataset,
    out_dir: &Path,
    opts: &TrainOptions,
    on_step: Option<&mut dyn FnMut(&Metrics)>,
) -> Result<TrainSummary> {
    let started = Instant::now();
    let device = &opts.device;
    let resume_from = prepare_out_dir(out_dir, opts.resume)?;
    let unnorm_key = unnorm_key(cfg, dataset);
    let mut run = start_run(
        cfg,
        dataset,
        out_dir,
        resume_from.as_deref(),
        &unnorm_key,
        device,
    )?;
    let prepared = PreparedData::new(
        dataset,
        run.store.config(),
        run.store.tokenizer(),
        run.stats.get(&unnorm_key)?.clone(),
        cfg.grounding.as_ref(),
        &cfg.data,
        device,
    )?;
    let mut batcher = prepared.batcher(cfg.window, &cfg.data, cfg.seed)?;
    prepared.check_frame_budget(&cfg.data, cfg.batch_size, cfg.window)?;
    let record = RunRecord {
        cfg,
        out_dir,
        fingerprint: DatasetFingerprint {
            episodes: dataset.episodes.len(),
            frames: dataset.num_frames(),
            tasks: dataset.tasks.len(),
            windows_per_epoch: batcher.windows_per_epoch(),
        },
        unnorm_key,
    };
    if let (Some(dir), Some(saved)) = (&resume_from, &run.saved) {
        record.check_same_dataset(dir, saved)?;
    }
    let end = opts
        .stop_at
        .map_or(cfg.steps, |s| s.clamp(run.start, cfg.steps));
    let steps = run_steps(&record, &mut run, &mut batcher, end, opts.quiet, on_step)?;
    let final_dir = if end == cfg.steps {
        Some(checkpoint::write_final(out_dir, &run.store, &run.stats)?)
    } else {
        None
    };
    let (final_loss, final_l1) = match (&steps.last, steps.log.history.last()) {
        (Some(m), _) | (None, Some(m)) => (m.loss, m.l1),
        (None, None) => (f64::NAN, f64::NAN),
    };
    let (trained_parameters, total_parameters) = run.store.counts();
    let summary = TrainSummary {
        final_loss,
        final_l1,
        steps: end,
        steps_run: end - run.start,
        wall_time: started.elapsed(),
        checkpoint: steps.checkpoint.or(resume_from).ok_or_else(|| {
            TrainError::checkpoint(out_dir, "no step was run and no checkpoint exists")
        })?,
        final_dir,
        curves: draw_curves(&steps.log.history, &run.store.config().name, out_dir),
        metrics: steps.log.path,
        trained_parameters,
        total_parameters,
        frames: prepared.frame_stats(),
    };
    if !opts.quiet {
        print_summary(&run.store.config().name, &summary);
    }
    Ok(summary)
}

/// What the steps of one invocation leave behind.
struct StepsRun {
    /// The metrics of the last step run.
    last: Option<Metrics>,
    log: MetricsLog,
    /// The newest checkpoint written.
    checkpoint: Option<PathBuf>,
}

/// Runs the optimiser steps `run.start..end` with metrics, progress and checkpoints.
fn run_steps(
    record: &RunRecord,
    run: &mut RunStart,
    batcher: &mut Batcher,
    end: usize,
    quiet: bool,
    mut on_step: Option<&mut dyn FnMut(&Metrics)>,
) -> Result<StepsRun> {
    let cfg = record.cfg;
    let start = run.start;
    let mut log = MetricsLog::open(record.out_dir, start)?;
    let (trained_parameters, total_parameters) = run.store.counts();
    tracing::info!(
        "training {} ({} of {} parameters trained) on {} windows, steps {start}..{end}",
        run.store.config().name,
        trained_parameters,
        total_parameters,
        record.fingerprint.windows_per_epoch
    );
    let trained = trained_vars(&run.store, run.grounding.as_ref());
    let model = Trained {
        store: &run.store,
        grounding: run.grounding.as_ref(),
        vars: &trained,
    };
    let bar = progress_bar(cfg.steps, start, quiet);
    let schedule = LrSchedule::new(cfg);
    let mut interval = Interval::default();
    let (mut last, mut checkpoint) = (None, None);
    for step in start..end {
        let step_started = Instant::now();
        let (lr, tau) = (schedule.at(step), cfg.tau_at(step));
        let sums = avavla_model::ops::on_kernel_pool(|| {
            optimiser_step(cfg, &model, &mut run.optimizer, batcher, step, lr, tau)
        })?;
        let done = step + 1;
        let rate = 1.0 / step_started.elapsed().as_secs_f64();
        let mut step_metrics = sums.metrics(done, lr, tau, run.store.config().use_ava, rate);
        step_metrics.ava_gate = gate_value(&trained)?;
        if let Some(cb) = on_step.as_mut() {
            cb(&step_metrics);
        }
        bar.set_position(done as u64);
        bar.set_message(progress_message(&step_metrics));
        interval.sums.add(&sums);
        if done.is_multiple_of(cfg.log_every) || done == end {
            log.append(interval.take(&step_metrics))?;
        }
        last = Some(step_metrics);
        let periodic = cfg.checkpoint_every > 0 && done.is_multiple_of(cfg.checkpoint_every);
        if periodic || done == end {
            checkpoint = Some(record.save_checkpoint(&model, &run.optimizer, &run.stats, done)?);
        }
    }
    bar.finish_and_clear();
    Ok(StepsRun {
        last,
        log,
        checkpoint,
    })
}

/// Creates the output folder and removes partial writes of a killed run; returns the
/// checkpoint to resume from (none for a fresh start; a fresh start into a folder that
/// already holds checkpoints is an error).
fn prepare_out_dir(out_dir: &Path, resume: bool) -> Result<Option<PathBuf>> {
    std::fs::create_dir_all(out_dir).map_err(|e| TrainError::io(out_dir, e))?;
    checkpoint::remove_partial_writes(out_dir)?;
    if !resume {
        if checkpoint::has_checkpoints(out_dir)? {
            return Err(TrainError::checkpoint(
                out_dir.join(checkpoint::CHECKPOINTS_DIR),
                "already holds checkpoints: resume the run or use a new output folder",
            ));
        }
        return Ok(None);
    }
    let found = checkpoint::latest(out_dir)?;
    if found.is_none() {
        tracing::warn!(
            "no checkpoint in {}: starting from scratch",
            out_dir.display()
        );
    }
    Ok(found)
}

/// The key of the run's statistics: the config's, or the dataset folder's name.
fn unnorm_key(cfg: &TrainConfig, dataset: &Dataset) -> String {
    cfg.data.unnorm_key.clone().unwrap_or_else(|| {
        dataset.root.file_name().map_or_else(
            || "dataset".to_string(),
            |n| n.to_string_lossy().to_string(),
        )
    })
}

/// The sums of the steps since the last metrics line.
struct Interval {
    sums: Sums,
    started: Instant,
}

impl Default for Interval {
    fn default() -> Self {
        Interval {
            sums: Sums::default(),
            started: Instant::now(),
        }
    }
}

impl Interval {
    /// The interval's mean metrics (step, lr and tau of its last step `now`), and a new
    /// interval.
    fn take(&mut self, now: &Metrics) -> Metrics {
        let rate = self.sums.n as f64 / self.started.elapsed().as_secs_f64();
        let ava = now.l_omega.is_some();
        let mut m = self.sums.metrics(now.step, now.lr, now.tau, ava, rate);
        m.ava_gate = now.ava_gate;
        *self = Interval::default();
        m
    }
}

/// What a run's checkpoints record besides the parameters and the optimiser.
struct RunRecord<'a> {
    cfg: &'a TrainConfig,
    out_dir: &'a Path,
    fingerprint: DatasetFingerprint,
    unnorm_key: String,
}

impl RunRecord<'_> {
    /// A resumed run must train on the dataset its checkpoint was trained on.
    fn check_same_dataset(&self, dir: &Path, saved: &TrainerState) -> Result<()> {
        if saved.dataset == self.fingerprint && saved.unnorm_key == self.unnorm_key {
            return Ok(());
        }
        Err(TrainError::checkpoint(
            dir,
            format!(
                "trained on another dataset ({:?}, unnorm_key {:?}); this one is {:?}, {:?}",
                saved.dataset, saved.unnorm_key, self.fingerprint, self.unnorm_key
            ),
        ))
    }

    /// Writes the training checkpoint after `done` steps; returns its folder.
    fn save_checkpoint(
        &self,
        model: &Trained,
        optimizer: &Optimizer,
        stats: &DatasetStatistics,
        done: usize,
    ) -> Result<PathBuf> {
        let cfg = self.cfg;
        let state = TrainerState {
            format: STATE_FORMAT,
            step: done,
            total_steps: cfg.steps,
            config_hash: cfg.config_hash(),
            config: cfg.resume_identity(),
            seed: cfg.seed,
            micro_batches: (done * cfg.grad_accum) as u64,
            dataset: self.fingerprint.clone(),
            unnorm_key: self.unnorm_key.clone(),
        };
        let snapshot = Snapshot {
            store: model.store,
            optimizer,
            state: &state,
            stats,
            grounding: model.grounding,
        };
        let dir = checkpoint::save(self.out_dir, &snapshot, cfg.keep_last)?;
        tracing::info!("checkpoint {}", dir.display());
        Ok(dir)
    }
}

/// Draws `OUT/training_curves.png`; a failure is a warning, not an error.
fn draw_curves(history: &[Metrics], title: &str, out_dir: &Path) -> Option<PathBuf> {
    let path = out_dir.join(CURVES_FILE);
    match plot::training_curves(history, title, &path) {
        Ok(()) => Some(path),
        Err(e) => {
            tracing::warn!("could not draw {}: {e}", path.display());
            None
        }
    }
}

fn print_summary(name: &str, summary: &TrainSummary) {
    println!(
        "trained {} for {} steps ({} this run) in {:.1}s: loss {:.4}, L1 {:.4} -> {}",
        name,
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
    let f = &summary.frames;
    if f.streaming {
        let wall = summary.wall_time.as_secs_f64().max(1e-9);
        println!(
            "frames streamed: {} decoded ({:.0} frames/s per decoding thread), {} used by \
             the steps ({:.0} frames/s), {} not ready in time ({:.1} s stalled), cache \
             peak {:.0} MB",
            f.decoded,
            f.decoded as f64 / f.decode_seconds.max(1e-9),
            f.served,
            f.served as f64 / wall,
            f.misses,
            f.stall_seconds,
            f.peak_bytes as f64 / (1 << 20) as f64
        );
    }
}

/// Where a run starts: fresh parameters and statistics, or a checkpoint's.
struct RunStart {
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

/// g = tanh(a) of the AVA module's modulation gate, when the model has one.
fn gate_value(vars: &BTreeMap<String, Var>) -> Result<Option<f64>> {
    let Some(a) = vars.get(&format!("{AVA_PREFIX}.gate")) else {
        return Ok(None);
    };
    Ok(Some(f64::from(a.as_tensor().tanh()?.to_vec1::<f32>()?[0])))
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

fn start_run(
    cfg: &TrainConfig,
    dataset: &Dataset,
    out_dir: &Path,
    resume_from: Option<&Path>,
    unnorm_key: &str,
    device: &Device,
) -> Result<RunStart> {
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
        return Ok(RunStart {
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
    Ok(RunStart {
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
    let ratio = cfg.prune_ratio_at(step);
    // The prunings each micro-batch runs with, their losses averaged.
    let passes = match cfg.train_prune_paired && ratio > 0.0 {
        true => vec![0.0, ratio],
        false => vec![ratio],
    };
    let loss_opts = passes
        .iter()
        .map(|&r| {
            Ok(LossOptions {
                tau,
                detach_after: cfg.detach_after,
                lambda_omega: cfg.lambda_omega,
                omega_target: cfg.omega_target,
                grounding_weight: cfg.grounding.as_ref().map_or(0.0, |g| g.weight),
                omega_follow: cfg.omega_follow,
                pruning: Pruning::new(r, PruneRule::Avavla)?,
                omega_off: !cfg.ava_on_at(step),
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let vla = model.store.build_vla()?;
    let mut grads = BTreeMap::new();
    let mut sums = Sums::one_step();
    let accum = (cfg.grad_accum * passes.len()) as f64;
    for k in 0..cfg.grad_accum {
        let index = (step * cfg.grad_accum + k) as u64;
        let refs = batcher.micro_batch(index, cfg.batch_size);
        let batch = batcher.load(index, &refs)?;
        for opts in &loss_opts {
            let values = run_window(&vla, &batch, opts, model.grounding, |segment| {
                // No gradient crosses a segment boundary: back-propagate it now, free its
                // graph.
                let mut total = segment[0].total.clone();
                for s in &segment[1..] {
                    total = (total + &s.total)?;
                }
                let g = (total / accum)?.backward()?;
                accumulate(&mut grads, model.vars, &g)
            })?;
            sums.add_window(&values, accum);
        }
    }
    sums.grad_norm = clip_grad_norm(&mut grads, cfg.max_grad_norm)?;
    optimizer.step(model.vars, &grads, lr)?;
    Ok(sums)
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
