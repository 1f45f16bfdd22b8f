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
use avavla_data::{Dataset, FeatureMap, UnnormStatistics};
use avavla_model::bench::{measure_step, random_observation};
use avavla_model::vla::{PruneRule, Pruning};
use avavla_model::VlaModel;
use avavla_sim::{SimConfig, Suite};
use avavla_train::{train_dataset, TrainOptions};
use candle_core::Device;
use indicatif::{ProgressBar, ProgressStyle};

use crate::ablation::{train_config, Plan, Variant, PRESET, PRUNE_RATIOS};
use crate::report::{self, PruneRow, Report, TrainingRow};
use avavla_eval::closed_loop::{evaluate, EvalOptions, SuiteResult, EVAL_SEED_BASE};
use avavla_eval::demos::{task_cycle, write_demos};

/// How many variants train (and evaluate) side by side: one per core, at most four.
fn workers() -> usize {
    std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(Variant::ALL.len())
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

/// Runs the whole quickstart into `out` on `device`, every variant trained with `seed`;
/// returns the report (also written to disk).
pub fn run(out: &Path, quick: bool, seed: u64, device: &Device) -> anyhow::Result<Report> {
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
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let job = Job {
        plan,
        seed,
        out,
        workers,
        device,
        bar: progress_bar(&plan),
    };
    let (dataset, base) = job.demonstrations()?;
    let trained = job.train_variants(&dataset, &base)?;
    let evaluated = job.evaluate_variants(&trained)?;
    let prune_sweep = job.prune_sweep(&evaluated[variant_index("full")])?;
    job.bar.finish_and_clear();

    let mut training = BTreeMap::new();
    let mut variants = BTreeMap::new();
    for ((v, (row, _)), (rates, _, _)) in Variant::ALL.iter().zip(trained).zip(evaluated) {
        training.insert(v.name().to_string(), row);
        variants.insert(v.name().to_string(), rates);
    }
    let report = Report {
        wall_seconds: started.elapsed().as_secs_f64(),
        plan,
        preset: PRESET.to_string(),
        training,
        variants,
        prune_sweep,
        seed,
        kernel_threads: candle_core::utils::get_num_threads(),
        host: avavla_model::host::Host::this(),
    };
    report::write(out, &report)?;
    Ok(report)
}

/// One progress bar over the run: demonstrations, training steps and evaluation episodes.
fn progress_bar(plan: &Plan) -> ProgressBar {
    let eval_units = |episodes: usize| -> u64 {
        (Suite::ALL.iter().map(|s| s.tasks().len()).sum::<usize>() * episodes) as u64
    };
    let total = plan.demo_episodes as u64
        + (Variant::ALL.len() * plan.train_steps) as u64
        + Variant::ALL.len() as u64 * eval_units(plan.eval_episodes_per_task)
        + (PRUNE_RATIOS.len() - 1) as u64 * eval_units(plan.prune_episodes_per_task);
    ProgressBar::new(total).with_style(
        ProgressStyle::with_template(
            "quickstart {bar:30} {percent:>3}% [{elapsed_precise} < {eta_precise}] {msg}",
        )
        .expect("valid template"),
    )
}

/// A trained variant: its training row and its final checkpoint.
type TrainedVariant = (TrainingRow, PathBuf);
/// An evaluated variant: its results per suite, the loaded model and its statistics.
type EvaluatedVariant = (BTreeMap<String, SuiteResult>, VlaModel, UnnormStatistics);

/// The parts of a quickstart run, sharing its plan, folder, workers and progress bar.
struct Job<'a> {
    plan: Plan,
    seed: u64,
    out: &'a Path,
    workers: usize,
    device: &'a Device,
    bar: ProgressBar,
}

impl Job<'_> {
    /// Writes the demonstrations (fresh) and the pretrained base; opens the dataset.
    fn demonstrations(&self) -> anyhow::Result<(Dataset, PathBuf)> {
        self.bar.set_message("demonstrations");
        let data_dir = self.out.join("data");
        if data_dir.exists() {
            std::fs::remove_dir_all(&data_dir)
                .with_context(|| format!("removing the previous {}", data_dir.display()))?;
        }
        let sim = SimConfig {
            image_size: avavla_model::VlaConfig::preset(PRESET)?.image_size,
            ..SimConfig::default()
        };
        let tasks = task_cycle(&Suite::ALL, self.plan.demo_task_weights)?;
        write_demos(&tasks, self.plan.demo_episodes, &sim, &data_dir, false)?;
        let base = crate::pretrain::write_base(&self.out.join("base"))?;
        self.bar.inc(self.plan.demo_episodes as u64);
        Ok((Dataset::open(&data_dir, &FeatureMap::default())?, base))
    }

    /// Fine-tunes every variant from `base` on `dataset`, `workers` at a time.
    fn train_variants(
        &self,
        dataset: &Dataset,
        base: &Path,
    ) -> anyhow::Result<Vec<TrainedVariant>> {
        self.bar.set_message(format!(
            "training {} variants, {} at a time",
            Variant::ALL.len(),
            self.workers
        ));
        parallel_map(&Variant::ALL, self.workers, |&variant| {
            let name = variant.name();
            let mut cfg = train_config(&self.plan, base, variant)?;
            cfg.seed = self.seed;
            let run_dir = self.out.join("train").join(name);
            if run_dir.exists() {
                std::fs::remove_dir_all(&run_dir)
                    .with_context(|| format!("removing the previous {}", run_dir.display()))?;
            }
            let opts = TrainOptions {
                quiet: true,
                device: self.device.clone(),
                ..Default::default()
            };
            let mut tick = |_: &avavla_train::Metrics| self.bar.inc(1);
            let summary = train_dataset(&cfg, dataset, &run_dir, &opts, Some(&mut tick))
                .with_context(|| format!("training variant {name}"))?;
            let final_dir = summary
                .final_dir
                .clone()
                .context("training finished without a final checkpoint")?;
            if let Some(curves) = &summary.curves {
                std::fs::copy(curves, self.out.join(format!("training_curves_{name}.png")))
                    .with_context(|| format!("copying {}", curves.display()))?;
            }
            let row = TrainingRow {
                final_loss: summary.final_loss,
                final_l1: summary.final_l1,
                steps: summary.steps,
                seconds: summary.wall_time.as_secs_f64(),
            };
            Ok((row, final_dir))
        })
    }

    /// Evaluates every trained variant on both suites (omega strips of the AVA variants'
    /// memory episodes).
    fn evaluate_variants(
        &self,
        trained: &[TrainedVariant],
    ) -> anyhow::Result<Vec<EvaluatedVariant>> {
        self.bar.set_message("evaluating");
        parallel_map(&Variant::ALL, self.workers, |&variant| {
            let name = variant.name();
            let dir = &trained[variant_index(name)].1;
            let model = VlaModel::load(dir, self.device)?;
            let stats = avavla_eval::checkpoint_statistics(dir)?;
            let strips = ["ava", "full"]
                .contains(&name)
                .then(|| self.out.join("omega_strips").join(name));
            let mut per_suite = BTreeMap::new();
            for suite in Suite::ALL {
                let opts = EvalOptions {
                    episodes_per_task: self.plan.eval_episodes_per_task,
                    seed_base: EVAL_SEED_BASE,
                    pruning: Pruning::NONE,
                    strip_dir: strips.clone().filter(|_| suite == Suite::Memory),
                    target_only: false,
                    open_loop_steps: None,
                };
                per_suite.insert(
                    suite.to_string(),
                    evaluate(&model, &stats, suite, &opts, &self.bar)
                        .with_context(|| format!("evaluating variant {name} on {suite}"))?,
                );
            }
            Ok((per_suite, model, stats))
        })
    }

    /// The full model's success rates at every prune ratio, then its step latency at each
    /// (timed alone, after the parallel work, one ratio after the other).
    fn prune_sweep(&self, full: &EvaluatedVariant) -> anyhow::Result<Vec<PruneRow>> {
        let (full_rates, full, stats) = full;
        self.bar.set_message("prune sweep");
        let pruned = parallel_map(&PRUNE_RATIOS[1..], self.workers, |&ratio| {
            let opts = EvalOptions {
                episodes_per_task: self.plan.prune_episodes_per_task,
                seed_base: EVAL_SEED_BASE,
                pruning: Pruning::new(ratio, PruneRule::Avavla)?,
                strip_dir: None,
                target_only: false,
                open_loop_steps: None,
            };
            Ok([
                evaluate(full, stats, Suite::Memory, &opts, &self.bar)?.rate,
                evaluate(full, stats, Suite::Mdp, &opts, &self.bar)?.rate,
            ])
        })?;
        let obs = random_observation(full.config(), 0);
        // The saving where it is real: at 32 visual tokens the quickstart's step barely
        // shrinks; the `small` preset (random weights, 512 visual tokens) shows it.
        let small_cfg = avavla_model::VlaConfig::preset(SMALL_PRESET)?;
        let tokenizer = avavla_model::PromptTokenizer::word_level(avavla_sim::vocabulary())?;
        let small = VlaModel::random(&small_cfg, tokenizer, 0, self.device)?;
        let small_obs = random_observation(&small_cfg, 0);
        let mut prune_sweep = Vec::new();
        for (i, ratio) in PRUNE_RATIOS.into_iter().enumerate() {
            let [memory_rate, mdp_rate] = match i {
                // The unpruned full model was evaluated above; reuse those episodes.
                0 => [full_rates["memory"].rate, full_rates["mdp"].rate],
                _ => pruned[i - 1],
            };
            let timing = measure_step(full, std::slice::from_ref(&obs), ratio, 10)?;
            let small_timing = measure_step(&small, std::slice::from_ref(&small_obs), ratio, 5)?;
            prune_sweep.push(PruneRow {
                ratio,
                memory_rate,
                mdp_rate,
                step_ms: timing.step_ms_median,
                small_step_ms: small_timing.step_ms_median,
            });
        }
        Ok(prune_sweep)
    }
}

/// The preset whose step time the prune sweep reports beside the quickstart's.
const SMALL_PRESET: &str = "small";

fn variant_index(name: &str) -> usize {
    Variant::ALL
        .iter()
        .position(|v| v.name() == name)
        .expect("a known variant")
}

/// Paths the quickstart writes, for the CLI's closing message.
pub fn outputs(out: &Path) -> Vec<PathBuf> {
    ["report.md", "report.json", "success_rates.png"]
        .iter()
        .map(|f| out.join(f))
        .collect()
}
