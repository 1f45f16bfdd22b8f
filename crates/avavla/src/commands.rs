//! Implementations of the subcommands: argument structs and the glue that calls into the
//! library crates and prints results.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::Context;
use avavla_lab::ablation::Variant;
use avavla_lab::probe::Readout;
use avavla_lab::probe_scene::ProbeScene;
use avavla_model::bench::{self, BenchOptions, BenchRow};
use avavla_model::checkpoint::{init_model, parameter_shapes, save_checkpoint, varmap_tensors};
use avavla_model::vla::{AVA_PREFIX, STATE_MLP_PREFIX};
use avavla_model::{PromptTokenizer, VlaConfig};
use avavla_train::config::OptimizerKind;
use clap::Args;

use crate::device::{DeviceArg, DtypeArg};

/// The word-level tokenizer of the presets trained from scratch: the simulator's
/// instruction vocabulary plus the prompt template.
pub fn default_tokenizer() -> anyhow::Result<PromptTokenizer> {
    Ok(PromptTokenizer::word_level(avavla_sim::vocabulary())?)
}

#[derive(Args)]
pub struct InitArgs {
    /// Preset name (tiny, small, qwen2.5-0.5b, openvla-oft-7b).
    #[arg(long)]
    preset: String,
    /// Output checkpoint directory.
    #[arg(long, required_unless_present = "dry_run")]
    out: Option<PathBuf>,
    /// Seed of the parameter initialisation.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Only report the parameter count, computed from the shapes; allocates no weights.
    #[arg(long)]
    dry_run: bool,
}

fn human(n: usize) -> String {
    match n {
        n if n >= 1_000_000_000 => format!("{:.3} B", n as f64 / 1e9),
        n if n >= 1_000_000 => format!("{:.2} M", n as f64 / 1e6),
        n => format!("{:.1} K", n as f64 / 1e3),
    }
}

/// Parameter counts grouped by component.
fn count_by_component(cfg: &VlaConfig) -> anyhow::Result<BTreeMap<String, usize>> {
    let mut groups = BTreeMap::new();
    for (name, shape) in parameter_shapes(cfg)? {
        let group = match name.split('.').collect::<Vec<_>>().as_slice() {
            ["vision_backbone", branch, ..] => format!("vision_backbone.{branch}"),
            [first, ..] => first.to_string(),
            [] => unreachable!("parameter names are never empty"),
        };
        *groups.entry(group).or_insert(0) += shape.iter().product::<usize>();
    }
    Ok(groups)
}

pub fn init(args: InitArgs) -> anyhow::Result<()> {
    let cfg = VlaConfig::preset(&args.preset)?;
    let groups = count_by_component(&cfg)?;
    let total: usize = groups.values().sum();
    let ava: usize = groups
        .iter()
        .filter(|(g, _)| [AVA_PREFIX, STATE_MLP_PREFIX].contains(&g.as_str()))
        .map(|(_, n)| n)
        .sum();
    println!("preset {}: {} parameters ({total})", cfg.name, human(total));
    for (group, n) in &groups {
        println!("  {group:<36} {:>12}", human(*n));
    }
    println!(
        "  AVA additions (ava.* + recurrent_state_mlp.*): {} = {:.2} % of the model",
        human(ava),
        100.0 * ava as f64 / total as f64
    );
    if args.dry_run {
        return Ok(());
    }
    let out = args.out.expect("clap requires --out without --dry-run");
    let tokenizer = default_tokenizer()?;
    let (_, varmap) = init_model(&cfg, &tokenizer, args.seed, &candle_core::Device::Cpu)?;
    save_checkpoint(&out, &cfg, &varmap_tensors(&varmap), &tokenizer)
        .with_context(|| format!("writing {}", out.display()))?;
    println!("wrote {}", out.display());
    Ok(())
}

#[derive(Args)]
pub struct BenchArgs {
    #[arg(long, default_value = "small")]
    preset: String,
    /// Bench the shapes of this checkpoint (avavla's or OpenVLA-OFT's) instead of a preset;
    /// the timed models are random, as weights do not change the timing.
    #[arg(long, conflicts_with = "preset")]
    checkpoint: Option<PathBuf>,
    #[command(flatten)]
    oft: avavla_serve::OftArgs,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
    /// Timed steps per row (after one warm-up step; the rows take turns, one step each);
    /// the median is reported.
    #[arg(long, default_value_t = 5)]
    iters: usize,
    /// Episodes stepped together in each row (the server's dynamic batch; 1: one policy
    /// step). Each gets its own random observation and recurrent state.
    #[arg(long, default_value_t = 1)]
    batch: usize,
    #[command(flatten)]
    device: DeviceArg,
    #[command(flatten)]
    dtype: DtypeArg,
}

/// The config and tokenizer `bench` times: a checkpoint's, else the preset's.
fn bench_model(args: &BenchArgs) -> anyhow::Result<(VlaConfig, PromptTokenizer)> {
    match &args.checkpoint {
        Some(dir) if avavla_model::hf::is_hf_checkpoint(dir) => {
            let ckpt = avavla_model::hf::HfCheckpoint::open(dir, &args.oft.options())?;
            Ok((ckpt.cfg, ckpt.tokenizer))
        }
        Some(dir) => Ok(avavla_model::checkpoint::read_config_and_tokenizer(dir)?),
        None => Ok((VlaConfig::preset(&args.preset)?, default_tokenizer()?)),
    }
}

pub fn bench(args: BenchArgs) -> anyhow::Result<()> {
    let (cfg, tokenizer) = bench_model(&args)?;
    let header = format!(
        "{:>5} {:>6} {:>8} {:>12} {:>12} {:>10}",
        "ava", "prune", "seq_len", "GFLOP/step", "step ms", "GFLOP/s"
    );
    let line = |r: &BenchRow| {
        format!(
            "{:>5} {:>6.2} {:>8} {:>12.2} {:>12.1} {:>10.1}",
            r.ava, r.prune_ratio, r.seq_len, r.gflops_per_step, r.step_ms_median, r.achieved_gflops
        )
    };
    // The models are built first, then the rows take turns step by step.
    let bar = match args.json {
        true => indicatif::ProgressBar::hidden(),
        false => indicatif::ProgressBar::new(args.iters.max(1) as u64).with_style(
            indicatif::ProgressStyle::with_template(
                "bench {bar:30} {pos}/{len} rounds (a step of every row each) eta {eta}",
            )?,
        ),
    };
    let report = bench::run(
        &cfg,
        &tokenizer,
        BenchOptions {
            iters: args.iters,
            batch: args.batch,
            device: args.device.open()?,
            dtype: args.dtype.get(),
        },
        |done| bar.set_position(done as u64),
    )?;
    bar.finish_and_clear();
    if !args.json {
        println!(
            "preset {} ({} threads, {} episode(s) per step)",
            cfg.name,
            candle_core::utils::get_num_threads(),
            args.batch.max(1)
        );
        println!("{header}");
        report.rows.iter().for_each(|row| println!("{}", line(row)));
    }
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "parameters {} ({}); AVA over OFT {:.3}x (the rows took turns, one step each); \
             {} GEMM peak {:.1} GFLOP/s; linear weights {}\nhost: {}",
            human(report.params),
            report.params,
            report.ava_over_oft,
            report.dtype,
            report.gemm_peak_gflops,
            match report.packed_weights {
                true => "packed once (AVX2 + FMA)",
                false => "packed by gemm at every product",
            },
            report.host.summary()
        );
    }
    Ok(())
}

#[derive(Args)]
pub struct ExportArgs {
    /// Checkpoint directory, avavla's or OpenVLA-OFT's.
    #[arg(long)]
    checkpoint: PathBuf,
    /// Output directory in OpenVLA-OFT's layout (replaced if it exists).
    #[arg(long)]
    out: PathBuf,
    /// For an OFT source, the step read (default: its newest); for avavla's layout, the
    /// step in the component file names (default 0).
    #[arg(long)]
    step: Option<u64>,
    /// dtype of the written tensors: f32 (the exported model is exactly this one) or bf16
    /// (as finetune.py saves: model and action head bf16, proprio projector f32; rounds
    /// weights trained in f32).
    #[arg(long, default_value = "f32", value_parser = ["f32", "bf16"])]
    dtype: String,
    /// Largest safetensors shard, in MB (HF's default: 5000).
    #[arg(long, default_value_t = 5000)]
    max_shard_mb: u64,
}

pub fn export(args: ExportArgs) -> anyhow::Result<()> {
    use avavla_model::hf::export::{export, ExportOptions};
    let opts = ExportOptions {
        step: args.step,
        dtype: match args.dtype.as_str() {
            "bf16" => candle_core::DType::BF16,
            _ => candle_core::DType::F32,
        },
        max_shard_bytes: args.max_shard_mb.saturating_mul(1_000_000),
    };
    let report = export(&args.checkpoint, &args.out, &opts)?;
    println!(
        "wrote {}: {} tensors in {} shard(s), step {}, {} weights (constants of {})",
        args.out.display(),
        report.tensors,
        report.shards,
        report.step,
        args.dtype,
        report.platform
    );
    if !report.zero_filled.is_empty() {
        println!(
            "{} tensors that no action depends on were not in the source and are zeros (the last ViT blocks, final norms, SigLIP's pooling head, lm_head)",
            report.zero_filled.len()
        );
    }
    if let Some(a) = &report.ava {
        let sinks = if a.sink_tokens.is_empty() {
            "None".to_string()
        } else {
            format!("{:?}", a.sink_tokens)
        };
        println!(
            "AVA module: run the reference's AttentionWeightGenerator with score_config=({}, {}, {}), \
             sink_ids={sinks} and temporal_feature_layer=-2 (settings no file records; an \
             OpenVLA-OFT-layout source's sinks are its evaluation's, not known here)",
            a.s_pos, a.s_neg, a.bias
        );
    }
    for name in &report.missing {
        println!(
            "warning: the source has no {name}; the reference needs it to unnormalise actions"
        );
    }
    Ok(())
}

#[derive(Args)]
pub struct DemosArgs {
    /// Task suite(s): mdp, memory, or all.
    #[arg(long, default_value = "all")]
    suite: String,
    /// Number of episodes (tasks taken round-robin).
    #[arg(long, default_value_t = 100)]
    episodes: usize,
    /// Output dataset directory (must not exist).
    #[arg(long)]
    out: PathBuf,
    /// Camera resolution in pixels.
    #[arg(long, default_value_t = avavla_sim::SimConfig::default().image_size)]
    image_size: usize,
    /// `TASK=N`: TASK gets N episodes per round of the round-robin instead of one
    /// (repeatable; the quickstart's mix is `--weight pick_place=3`).
    #[arg(long = "weight", value_parser = parse_task_weight)]
    weights: Vec<(String, usize)>,
}

fn parse_task_weight(arg: &str) -> Result<(String, usize), String> {
    let (task, n) = arg
        .split_once('=')
        .ok_or_else(|| format!("{arg:?}: expected TASK=N, e.g. pick_place=3"))?;
    let n = n
        .parse()
        .map_err(|e| format!("{arg:?}: the weight {n:?} is not a whole number ({e})"))?;
    Ok((task.to_string(), n))
}

#[derive(Args)]
pub struct DataInfoArgs {
    /// LeRobot dataset directory.
    dir: PathBuf,
}

/// Prints what a dataset holds, from its metadata alone.
pub fn data_info(args: DataInfoArgs) -> anyhow::Result<()> {
    print!("{}", avavla_data::lerobot::inspect::contents(&args.dir)?);
    Ok(())
}

#[derive(Args)]
pub struct DataCheckArgs {
    /// LeRobot dataset directory.
    dir: PathBuf,
    /// Camera features, in model order (comma-separated).
    #[arg(long, value_delimiter = ',', default_values_t = avavla_data::FeatureMap::default().cameras)]
    cameras: Vec<String>,
    /// Proprio state feature.
    #[arg(long, default_value_t = avavla_data::FeatureMap::default().state)]
    state: String,
    /// Action feature.
    #[arg(long, default_value_t = avavla_data::FeatureMap::default().action)]
    action: String,
}

/// Reads the whole dataset with the given features and names every problem; fails when
/// there is one.
pub fn data_check(args: DataCheckArgs) -> anyhow::Result<()> {
    let map = avavla_data::FeatureMap {
        cameras: args.cameras,
        state: args.state,
        action: args.action,
    };
    let problems = avavla_data::lerobot::inspect::check(&args.dir, &map);
    for p in &problems {
        println!("problem: {p}");
    }
    anyhow::ensure!(
        problems.is_empty(),
        "{}: {} problem(s) found",
        args.dir.display(),
        problems.len()
    );
    println!("{}: no problems found", args.dir.display());
    Ok(())
}

#[derive(Args)]
pub struct DecodeBenchArgs {
    /// MP4 files (for example a dataset's `videos/*/*/*.mp4`).
    #[arg(required = true)]
    files: Vec<PathBuf>,
    /// Seconds of decoding per file and decoder (whole-file passes, at least one).
    #[arg(long, default_value_t = 2.0)]
    seconds: f64,
}

/// Decodes every frame of each file, pass after pass, on this thread, and prints the
/// frames per second of each decoder this build has, in one table.
pub fn decode_bench(args: DecodeBenchArgs) -> anyhow::Result<()> {
    use avavla_data::lerobot::video;
    type Decode =
        fn(&std::path::Path, &[f64], f64) -> Result<Vec<avavla_data::RgbImage>, video::FrameError>;
    // (name, decode, whether it decodes AV1 only)
    let decoders: &[(&str, Decode, bool)] = &[
        ("avavla (rav1d)", video::decode_frames, true),
        #[cfg(feature = "ffmpeg")]
        (
            "FFmpeg (libaom for AV1)",
            video::decode_frames_through_ffmpeg,
            false,
        ),
    ];
    println!("| file | codec | size | frames | decoder | frames/s (1 thread) |");
    println!("|---|---|---|---|---|---|");
    for file in &args.files {
        let info = video::stream_info(file)
            .map_err(|e| anyhow::anyhow!("{}: {}", file.display(), e.message))?;
        let frames = (info.duration_s * info.fps).round() as usize;
        let times: Vec<f64> = (0..frames).map(|k| k as f64 / info.fps).collect();
        for &(name, decode, av1_only) in decoders {
            if av1_only && info.codec != "av1" {
                continue;
            }
            let started = std::time::Instant::now();
            let mut decoded = 0usize;
            while decoded == 0 || started.elapsed().as_secs_f64() < args.seconds {
                decoded += decode(file, &times, 1e-4)
                    .map_err(|e| anyhow::anyhow!("{}: {}", file.display(), e.message))?
                    .len();
            }
            let rate = decoded as f64 / started.elapsed().as_secs_f64();
            println!(
                "| {} | {} | {}x{} | {frames} | {name} | {rate:.0} |",
                file.display(),
                info.codec,
                info.width,
                info.height
            );
        }
    }
    Ok(())
}

/// `mdp`, `memory` or `all`.
pub fn parse_suites(name: &str) -> anyhow::Result<Vec<avavla_sim::Suite>> {
    if name == "all" {
        return Ok(avavla_sim::Suite::ALL.to_vec());
    }
    Ok(vec![name
        .parse()
        .map_err(|e| anyhow::anyhow!("--suite {name:?}: {e}"))?])
}

pub fn demos(args: DemosArgs) -> anyhow::Result<()> {
    let suites = parse_suites(&args.suite)?;
    let sim = avavla_sim::SimConfig {
        image_size: args.image_size,
        ..Default::default()
    };
    let t = std::time::Instant::now();
    let tasks = avavla_eval::demos::task_cycle(&suites, &args.weights)?;
    let frames = avavla_eval::demos::write_demos(&tasks, args.episodes, &sim, &args.out, true)?;
    println!(
        "wrote {} episodes, {frames} frames to {} in {:.1} s",
        args.episodes,
        args.out.display(),
        t.elapsed().as_secs_f64()
    );
    Ok(())
}

#[derive(Args)]
pub struct EvalArgs {
    /// Checkpoint directory, avavla's or OpenVLA-OFT's (with dataset_statistics.json).
    #[arg(long)]
    checkpoint: PathBuf,
    /// Task suite(s): mdp, memory, or all.
    #[arg(long, default_value = "all")]
    suite: String,
    /// Episodes per task.
    #[arg(long, default_value_t = 20)]
    episodes: usize,
    /// Fraction of visual tokens pruned by omega.
    #[arg(long, default_value_t = 0.0)]
    prune: f64,
    /// Key of dataset_statistics.json to use (default: its only key).
    #[arg(long)]
    unnorm_key: Option<String>,
    /// Which tokens pruning takes: `avavla` (the round(N (1 - prune)) highest by omega
    /// stay, the others leave the sequence) or `released` (the AVA-VLA release's: the
    /// int(N prune) lowest before the sink clamp get omega 0 and stay in the sequence).
    #[arg(long, default_value = "avavla")]
    prune_rule: avavla_model::vla::PruneRule,
    /// Write an omega heatmap strip of the first episode of every task here.
    #[arg(long)]
    strips: Option<PathBuf>,
    /// Fully observable tasks without their distractors (only the goal's objects): can
    /// the policy find its target at all?
    #[arg(long)]
    target_only: bool,
    /// Actions of each chunk executed before observing again (OpenVLA-OFT's
    /// `num_open_loop_steps`; default: the whole chunk).
    #[arg(long)]
    open_loop_steps: Option<usize>,
    #[command(flatten)]
    oft: avavla_serve::OftArgs,
    #[command(flatten)]
    device: DeviceArg,
    #[command(flatten)]
    dtype: DtypeArg,
}

pub fn eval(args: EvalArgs) -> anyhow::Result<()> {
    let model = avavla_model::VlaModel::load_as(
        &args.checkpoint,
        &args.device.open()?,
        args.dtype.get(),
        &args.oft.options(),
    )?;
    let stats =
        avavla_eval::checkpoint_statistics_for(&args.checkpoint, args.unnorm_key.as_deref())?;
    let suites = parse_suites(&args.suite)?;
    anyhow::ensure!(
        args.open_loop_steps != Some(0),
        "--open-loop-steps must be at least 1"
    );
    let opts = avavla_eval::closed_loop::EvalOptions {
        episodes_per_task: args.episodes,
        seed_base: avavla_eval::closed_loop::EVAL_SEED_BASE,
        pruning: avavla_model::vla::Pruning::new(args.prune, args.prune_rule).context("--prune")?,
        strip_dir: args.strips.clone(),
        target_only: args.target_only,
        open_loop_steps: args.open_loop_steps,
    };
    let total: usize = suites.iter().map(|s| s.tasks().len() * args.episodes).sum();
    let bar = indicatif::ProgressBar::new(total as u64).with_style(
        indicatif::ProgressStyle::with_template(
            "eval {bar:30} {pos}/{len} episodes {per_sec} eta {eta}",
        )?,
    );
    for suite in suites {
        let r = avavla_eval::closed_loop::evaluate(&model, &stats, suite, &opts, &bar)?;
        bar.suspend(|| {
            println!("suite {suite}: {}/{} = {:.1} %", r.successes, r.episodes, 100.0 * r.rate);
            for (what, l) in [
                ("omega", &r.localisation),
                ("LLM attention", &r.attention_localisation),
            ] {
                if let Some(l) = l {
                    println!(
                        "  {what}: top 30 % tokens on task-relevant pixels {:.1} % (random {:.1} %, {} steps)",
                        100.0 * l.top,
                        100.0 * l.random,
                        l.steps
                    );
                }
            }
            for (name, t) in &r.tasks {
                println!(
                    "  {name:<14} {:>3}/{:<3} {:>5.1} %  95% CI [{:>5.1}, {:>5.1}]  chance {:>5.1} %  \
                     wrong choice {:>3}, out of time {:>3}, L1 to the expert {:.3} first chunk, {:.3} later",
                    t.successes, t.episodes, 100.0 * t.rate, 100.0 * t.ci95[0], 100.0 * t.ci95[1], 100.0 * t.chance,
                    t.wrong, t.episodes - t.successes - t.wrong, t.expert_l1_first, t.expert_l1_later
                );
            }
        });
    }
    bar.finish_and_clear();
    Ok(())
}

#[derive(Args)]
pub struct QuickstartArgs {
    /// Output directory for data, checkpoints and the report.
    #[arg(long, default_value = "runs/quickstart")]
    out: PathBuf,
    /// The CI-sized run (a few minutes; numbers too small to mean anything).
    #[arg(long)]
    quick: bool,
    /// Training seed of every variant (init of the parts the base lacks, window order).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[command(flatten)]
    device: DeviceArg,
}

pub fn quickstart(args: QuickstartArgs) -> anyhow::Result<()> {
    let report =
        avavla_lab::quickstart::run(&args.out, args.quick, args.seed, &args.device.open()?)?;
    println!("{}", avavla_lab::report::markdown(&report));
    for path in avavla_lab::quickstart::outputs(&args.out) {
        println!("wrote {}", path.display());
    }
    Ok(())
}

#[derive(Args)]
pub struct TrainArgs {
    /// Training config (TOML; unknown keys are errors).
    #[arg(long)]
    config: PathBuf,
    /// LeRobot v3.0 dataset directory.
    #[arg(long)]
    data: PathBuf,
    /// Output directory (checkpoints, metrics.jsonl, training_curves.png, final/).
    #[arg(long)]
    out: PathBuf,
    /// Continue from the newest checkpoint in --out.
    #[arg(long)]
    resume: bool,
    #[command(flatten)]
    device: DeviceArg,
}

pub fn train(args: TrainArgs) -> anyhow::Result<()> {
    let cfg = avavla_train::TrainConfig::load(&args.config)?;
    let opts = avavla_train::TrainOptions {
        resume: args.resume,
        device: args.device.open()?,
        ..Default::default()
    };
    avavla_train::train(&cfg, &args.data, &args.out, &opts)?;
    Ok(())
}

#[derive(Args)]
pub struct MergeArgs {
    /// A training checkpoint (possibly with LoRA adapters).
    #[arg(long)]
    checkpoint: PathBuf,
    /// Output model checkpoint directory.
    #[arg(long)]
    out: PathBuf,
}

pub fn merge(args: MergeArgs) -> anyhow::Result<()> {
    avavla_train::merge(&args.checkpoint, &args.out)?;
    println!("wrote {}", args.out.display());
    Ok(())
}

#[derive(Args)]
pub struct PretrainArgs {
    /// Output model checkpoint directory (the committed base is assets/quickstart-base).
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = avavla_lab::pretrain::STEPS)]
    steps: usize,
    #[arg(long, default_value_t = avavla_lab::pretrain::BATCH)]
    batch: usize,
    /// Seed of the init and of the scenes.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[command(flatten)]
    device: DeviceArg,
}

pub fn pretrain(args: PretrainArgs) -> anyhow::Result<()> {
    let row = avavla_lab::pretrain::pretrain(
        &args.out,
        args.steps,
        args.batch,
        args.seed,
        false,
        &args.device.open()?,
    )?;
    println!(
        "pretrained the quickstart base on reaching scenes: {} steps x batch {}, L1 {:.4} -> {:.4} \
         (constant {:.4}, final/constant {:.2}) in {:.0} s; wrote {}",
        row.steps,
        args.batch,
        row.first_l1,
        row.final_l1,
        row.constant_l1,
        row.ratio(),
        row.seconds,
        args.out.display()
    );
    Ok(())
}

#[derive(Args)]
pub struct ProbeArgs {
    /// Model preset to probe.
    #[arg(long, default_value = avavla_lab::ablation::PRESET)]
    preset: String,
    /// Ablation variant of the preset (the quickstart's).
    #[arg(long, value_enum, default_value_t = Variant::Oft)]
    variant: Variant,
    /// Optimiser steps per read-out, each on a fresh synthetic batch.
    #[arg(long, default_value_t = 1000)]
    steps: usize,
    #[arg(long, default_value_t = 16)]
    batch: usize,
    /// Muon for the hidden weight matrices and AdamW for the rest, or AdamW for all.
    #[arg(long, value_enum, default_value_t = OptimizerKind::Muon)]
    optimizer: OptimizerKind,
    /// AdamW's learning rate.
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    /// Muon's learning rate.
    #[arg(long, default_value_t = avavla_train::config::DEFAULT_MUON_LR)]
    muon_lr: f64,
    /// Seed of the model init and of the images.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// What the images show.
    #[arg(long, value_enum, default_value_t = ProbeScene::Squares)]
    scene: ProbeScene,
    /// Side of the coloured square in pixels (`--scene squares`).
    #[arg(long, default_value_t = 6)]
    square: usize,
    /// Train the policy read-out with the colour-word grounding loss at this weight (the
    /// quickstart's recipe uses 1).
    #[arg(long)]
    grounding: Option<f64>,
    /// Write the policy read-out's trained model here as a checkpoint.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Read-outs to train, comma-separated.
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "policy,square_token,all_tokens"
    )]
    readouts: Vec<Readout>,
    /// Print one JSON object per read-out instead of a table.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    device: DeviceArg,
}

pub fn probe(args: ProbeArgs) -> anyhow::Result<()> {
    use avavla_lab::probe::{self, ProbeOptions};
    let mut cfg = VlaConfig::preset(&args.preset)?;
    (cfg.use_ava, cfg.state_init) = (args.variant.use_ava(), args.variant.state_init());
    let optimizer = args.optimizer;
    let mut scene = args.scene.build(&cfg, args.square)?;
    let opts = ProbeOptions {
        steps: args.steps,
        batch: args.batch,
        lr: args.lr,
        muon_lr: args.muon_lr,
        optimizer,
        seed: args.seed,
        grounding: args.grounding,
        save: args.out.clone(),
        quiet: args.json,
        device: args.device.open()?,
    };
    if !args.json {
        println!(
            "preset {} variant {}, scene {}{}: {} visual tokens, {} steps x batch {}, {} (lr {}, muon lr {})",
            cfg.name,
            args.variant.name(),
            scene.name(),
            opts.grounding.map_or(String::new(), |w| format!(", grounding loss x {w}")),
            cfg.visual_tokens(),
            opts.steps,
            opts.batch,
            optimizer.name(),
            opts.lr,
            opts.muon_lr
        );
        println!(
            "{:>12} {:>9} {:>9} {:>12} {:>15} {:>8}",
            "readout", "first L1", "final L1", "constant L1", "final/constant", "s"
        );
    }
    for &readout in &args.readouts {
        let row = probe::run(&cfg, readout, &opts, scene.as_mut())?;
        if args.json {
            println!("{}", serde_json::to_string(&row)?);
        } else {
            println!(
                "{:>12} {:>9.4} {:>9.4} {:>12.4} {:>15.2} {:>8.1}",
                readout.name(),
                row.first_l1,
                row.final_l1,
                row.constant_l1,
                row.ratio(),
                row.seconds
            );
        }
    }
    Ok(())
}

#[derive(Args)]
pub struct ServeArgs {
    #[command(flatten)]
    opts: avavla_serve::ServeOptions,
    #[command(flatten)]
    device: DeviceArg,
    #[command(flatten)]
    dtype: DtypeArg,
}

pub fn serve(args: ServeArgs) -> anyhow::Result<()> {
    let device = args.device.open()?;
    let serve = avavla_serve::serve(args.opts, device, args.dtype.get());
    tokio::runtime::Runtime::new()?.block_on(serve)
}
