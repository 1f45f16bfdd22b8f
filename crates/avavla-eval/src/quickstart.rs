//! `avavla quickstart`: the paper's ablation table in miniature, on this CPU.
//!
//! Demonstrations of both suites -> four variants trained on the same windows with the
//! same steps and tuning (OFT baseline, +state-init, +AVA, full AVA-VLA) -> closed-loop
//! evaluation of each on `mdp` and `memory` -> a prune sweep (0 / 50 / 70 / 90 %) of the
//! full model with step latency -> `report.md`, `report.json` and PNGs (training curves,
//! success bars, omega strips of memory episodes). Every number in the report is one this
//! run measured.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use avavla_data::{Dataset, FeatureMap};
use avavla_model::bench::{measure_step, random_observation};
use avavla_model::VlaModel;
use avavla_sim::{SimConfig, Suite};
use avavla_train::grounding::GroundingConfig;
use avavla_train::optim::OptimizerKind;
use avavla_train::{train_dataset, TrainConfig, TrainOptions};
use candle_core::Device;
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;

use crate::closed_loop::{evaluate, EvalOptions, SuiteResult, EVAL_SEED_BASE};
use crate::demos::write_demos;
use crate::report;

/// The model preset every variant starts from.
pub const PRESET: &str = "quickstart";
pub const PRUNE_RATIOS: [f64; 4] = [0.0, 0.5, 0.7, 0.9];

/// The four ablation variants: (name, use_ava, state_init).
pub const VARIANTS: [(&str, bool, bool); 4] = [
    ("oft", false, false),
    ("state_init", false, true),
    ("ava", true, false),
    ("full", true, true),
];

/// Sizes of one quickstart run.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Plan {
    pub demo_episodes: usize,
    pub train_steps: usize,
    pub batch_size: usize,
    pub eval_episodes_per_task: usize,
    pub prune_episodes_per_task: usize,
}

impl Plan {
    pub fn new(quick: bool) -> Self {
        if quick {
            Plan {
                demo_episodes: 14,
                train_steps: 4,
                batch_size: 2,
                eval_episodes_per_task: 2,
                prune_episodes_per_task: 1,
            }
        } else {
            // Sized for the budget on 2 cores: two variants train side by side at about
            // 2.0 (full) to 2.8 (OFT) steps per second each under Muon. 4,000 episodes
            // (about 100,000 frames, written in 10 s): fine-tuned from an experimental
            // base (pretrained on the mdp tasks' own scenes) on 700 episodes the OFT
            // variant reached mdp 16.7 %, on 4,000 31.7 % (one run each; README).
            Plan {
                demo_episodes: 4000,
                train_steps: 800,
                batch_size: 4,
                eval_episodes_per_task: 20,
                prune_episodes_per_task: 10,
            }
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct PruneRow {
    pub ratio: f64,
    pub memory_rate: f64,
    pub mdp_rate: f64,
    pub step_ms: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct TrainingRow {
    pub final_loss: f64,
    pub final_l1: f64,
    pub steps: usize,
    pub seconds: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub wall_seconds: f64,
    pub plan: Plan,
    pub preset: String,
    pub training: BTreeMap<String, TrainingRow>,
    pub variants: BTreeMap<String, BTreeMap<String, SuiteResult>>,
    pub prune_sweep: Vec<PruneRow>,
    /// Threads of candle's kernels during the run (the prune sweep's `step_ms` is a
    /// latency on this many threads).
    pub kernel_threads: usize,
}

/// The training recipe every variant shares: a fine-tune of the pretrained base `base`
/// (see [`crate::pretrain`]; the AVA module and the state MLP start fresh from the run's
/// seed) with Muon, as from scratch, and the grounding loss. Windows start at frame 0 of
/// each episode and span `WINDOW` policy steps (past-the-end steps masked), so that every
/// window holds a memory task's cue and the state is trained the way the policy runs,
/// from r^{-1} = 0 at the episode start; `WINDOW` covers the longest expert episode (44
/// frames).
fn train_config(
    plan: &Plan,
    base: &Path,
    use_ava: bool,
    state_init: bool,
) -> anyhow::Result<TrainConfig> {
    let mut cfg = TrainConfig::for_preset(PRESET, plan.train_steps, plan.batch_size);
    cfg.model.preset = None;
    cfg.model.init_checkpoint = Some(base.to_path_buf());
    cfg.optimizer = Some(OptimizerKind::Muon);
    cfg.model.use_ava = Some(use_ava);
    cfg.model.state_init = Some(state_init);
    cfg.window = WINDOW;
    cfg.lr = LR;
    cfg.data.start_stride = usize::MAX;
    cfg.data.allow_partial = true;
    cfg.checkpoint_every = 0;
    cfg.keep_last = 1;
    cfg.log_every = (plan.train_steps / 50).max(1);
    cfg.grounding = Some(sim_grounding());
    Ok(cfg)
}

/// The grounding loss over the simulator's named colours (see
/// `avavla_train::grounding`): the same for every variant.
pub fn sim_grounding() -> GroundingConfig {
    GroundingConfig {
        weight: GROUNDING_WEIGHT,
        colours: sim_colours()
            .into_iter()
            .map(|(w, c)| (w.to_string(), c))
            .collect(),
    }
}

/// The simulator's colour words and their sRGB bytes.
pub fn sim_colours() -> Vec<(&'static str, [u8; 3])> {
    avavla_sim::tasks::PALETTE
        .iter()
        .map(|(word, rgb)| (*word, rgb.map(|v| (v * 255.0).round() as u8)))
        .collect()
}

/// Weight of the grounding loss next to the action L1.
pub const GROUNDING_WEIGHT: f64 = 1.0;

/// Policy steps per training window (see [`train_config`]).
pub const WINDOW: usize = 6;
/// Peak learning rate of the shared recipe (3e-3 trained slower in a side-by-side run).
pub const LR: f64 = 1e-3;

/// How many variants train (and evaluate) side by side: one per core, at most four.
fn workers() -> usize {
    std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(VARIANTS.len())
}

/// Runs `job` over `items` on `workers` scoped threads pulling from a shared index;
/// results come back in input order, and the first error is returned.
fn parallel_map<T: Sync, R: Send>(
    items: &[T],
    workers: usize,
    job: impl Fn(&T) -> anyhow::Result<R> + Sync,
) -> anyhow::Result<Vec<R>> {
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results: Vec<std::sync::Mutex<Option<anyhow::Result<R>>>> =
        items.iter().map(|_| std::sync::Mutex::new(None)).collect();
    std::thread::scope(|scope| {
        for _ in 0..workers.max(1) {
            scope.spawn(|| loop {
                let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                let Some(item) = items.get(i) else { break };
                let r = job(item);
                let failed = r.is_err();
                *results[i].lock().unwrap_or_else(|p| p.into_inner()) = Some(r);
                if failed {
                    // Stop handing out work; the running jobs finish.
                    next.store(items.len(), std::sync::atomic::Ordering::Relaxed);
                }
            });
        }
    });
    let mut out = Vec::with_capacity(items.len());
    for r in results {
        match r.into_inner().unwrap_or_else(|p| p.into_inner()) {
            Some(r) => out.push(r?),
            None => anyhow::bail!("a job was skipped after another failed"),
        }
    }
    Ok(out)
}

/// Runs the whole quickstart into `out`; returns the report (also written to disk).
pub fn run(out: &Path, quick: bool) -> anyhow::Result<Report> {
    let started = Instant::now();
    let plan = Plan::new(quick);
    let workers = workers();
    if workers > 1 && std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // Side by side, each variant runs its kernels on its own core: two variants on two
        // cores trained 2.1x faster together than one after the other with two threads
        // each (these models are too small for candle's threaded matmul to pay off).
        // candle reads this variable at every matmul; set it before any thread starts.
        std::env::set_var("RAYON_NUM_THREADS", "1");
    }
    let model_cfg = avavla_model::VlaConfig::preset(PRESET)?;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let data_dir = out.join("data");
    if data_dir.exists() {
        std::fs::remove_dir_all(&data_dir)
            .with_context(|| format!("removing the previous {}", data_dir.display()))?;
    }

    let eval_units = |episodes: usize| -> u64 {
        (Suite::ALL.iter().map(|s| s.tasks().len()).sum::<usize>() * episodes) as u64
    };
    let total = plan.demo_episodes as u64
        + (VARIANTS.len() * plan.train_steps) as u64
        + VARIANTS.len() as u64 * eval_units(plan.eval_episodes_per_task)
        + (PRUNE_RATIOS.len() - 1) as u64 * eval_units(plan.prune_episodes_per_task);
    let bar = ProgressBar::new(total).with_style(
        ProgressStyle::with_template(
            "quickstart {bar:30} {percent:>3}% [{elapsed_precise} < {eta_precise}] {msg}",
        )
        .expect("valid template"),
    );

    bar.set_message("demonstrations");
    let sim = SimConfig {
        image_size: model_cfg.image_size,
        ..SimConfig::default()
    };
    write_demos(&Suite::ALL, plan.demo_episodes, &sim, &data_dir, false)?;
    let base = crate::pretrain::write_base(&out.join("base"))?;
    bar.inc(plan.demo_episodes as u64);
    let dataset = Dataset::open(&data_dir, &FeatureMap::default())?;

    bar.set_message(format!(
        "training {} variants, {workers} at a time",
        VARIANTS.len()
    ));
    let trained = parallel_map(&VARIANTS, workers, |&(name, use_ava, state_init)| {
        let cfg = train_config(&plan, &base, use_ava, state_init)?;
        let run_dir = out.join("train").join(name);
        if run_dir.exists() {
            std::fs::remove_dir_all(&run_dir)
                .with_context(|| format!("removing the previous {}", run_dir.display()))?;
        }
        let opts = TrainOptions {
            quiet: true,
            ..Default::default()
        };
        let mut tick = |_: &avavla_train::Metrics| bar.inc(1);
        let summary = train_dataset(&cfg, &dataset, &run_dir, &opts, Some(&mut tick))
            .with_context(|| format!("training variant {name}"))?;
        let final_dir = summary
            .final_dir
            .clone()
            .context("training finished without a final checkpoint")?;
        if let Some(curves) = &summary.curves {
            std::fs::copy(curves, out.join(format!("training_curves_{name}.png")))
                .with_context(|| format!("copying {}", curves.display()))?;
        }
        let row = TrainingRow {
            final_loss: summary.final_loss,
            final_l1: summary.final_l1,
            steps: summary.steps,
            seconds: summary.wall_time.as_secs_f64(),
        };
        Ok((row, final_dir))
    })?;

    bar.set_message("evaluating");
    let evaluated = parallel_map(&VARIANTS, workers, |&(name, _, _)| {
        let dir = &trained[variant_index(name)].1;
        let model = VlaModel::load(dir, &Device::Cpu)?;
        let stats = crate::checkpoint_statistics(dir)?;
        let strips = (name == "full").then(|| out.join("omega_strips"));
        let mut per_suite = BTreeMap::new();
        for suite in Suite::ALL {
            let opts = EvalOptions {
                episodes_per_task: plan.eval_episodes_per_task,
                seed_base: EVAL_SEED_BASE,
                prune_ratio: 0.0,
                strip_dir: strips.clone().filter(|_| suite == Suite::Memory),
                target_only: false,
            };
            per_suite.insert(
                suite.to_string(),
                evaluate(&model, &stats, suite, &opts, &bar)
                    .with_context(|| format!("evaluating variant {name} on {suite}"))?,
            );
        }
        Ok((per_suite, model, stats))
    })?;

    let (full, stats) = {
        let e = &evaluated[variant_index("full")];
        (&e.1, &e.2)
    };
    bar.set_message("prune sweep");
    let pruned = parallel_map(&PRUNE_RATIOS[1..], workers, |&ratio| {
        let opts = EvalOptions {
            episodes_per_task: plan.prune_episodes_per_task,
            seed_base: EVAL_SEED_BASE,
            prune_ratio: ratio,
            strip_dir: None,
            target_only: false,
        };
        Ok([
            evaluate(full, stats, Suite::Memory, &opts, &bar)?.rate,
            evaluate(full, stats, Suite::Mdp, &opts, &bar)?.rate,
        ])
    })?;
    // Latency is timed alone, after the parallel work, one ratio after the other.
    let obs = random_observation(full.config(), 0);
    let full_rates = &evaluated[variant_index("full")].0;
    let mut prune_sweep = Vec::new();
    for (i, ratio) in PRUNE_RATIOS.into_iter().enumerate() {
        let [memory_rate, mdp_rate] = match i {
            // The unpruned full model was evaluated above; reuse those episodes.
            0 => [full_rates["memory"].rate, full_rates["mdp"].rate],
            _ => pruned[i - 1],
        };
        let timing = measure_step(full, &obs, ratio, 10)?;
        prune_sweep.push(PruneRow {
            ratio,
            memory_rate,
            mdp_rate,
            step_ms: timing.step_ms_median,
        });
    }
    bar.finish_and_clear();

    let mut training = BTreeMap::new();
    let mut variants = BTreeMap::new();
    for (((name, _, _), (row, _)), (rates, _, _)) in VARIANTS.iter().zip(trained).zip(evaluated) {
        training.insert(name.to_string(), row);
        variants.insert(name.to_string(), rates);
    }
    let report = Report {
        wall_seconds: started.elapsed().as_secs_f64(),
        plan,
        preset: PRESET.to_string(),
        training,
        variants,
        prune_sweep,
        kernel_threads: candle_core::utils::get_num_threads(),
    };
    report::write(out, &report)?;
    Ok(report)
}

fn variant_index(name: &str) -> usize {
    VARIANTS
        .iter()
        .position(|v| v.0 == name)
        .expect("a known variant")
}

/// Paths the quickstart writes, for the CLI's closing message.
pub fn outputs(out: &Path) -> Vec<PathBuf> {
    ["report.md", "report.json", "success_rates.png"]
        .iter()
        .map(|f| out.join(f))
        .collect()
}
