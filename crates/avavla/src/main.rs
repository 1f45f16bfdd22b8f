//! The `avavla` command line: one subcommand per job, each a thin layer over the library
//! crate that owns the work (model, simulator, data, training, evaluation, serving).

mod commands;
mod device;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "avavla",
    version,
    about = "AVA-VLA: train, evaluate, benchmark and serve recurrent VLA policies"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Write a randomly initialised checkpoint for a preset (or count its parameters).
    Init(commands::InitArgs),
    /// Measure parameters, FLOPs and step latency of a preset's policy step.
    Bench(commands::BenchArgs),
    /// Can a preset learn, from scratch, where a square is in its image? Three read-outs.
    Probe(commands::ProbeArgs),
    /// Pretrain the quickstart's base on the simulator's reaching scenes (not an evaluation task).
    Pretrain(commands::PretrainArgs),
    /// Train AVA-VLA or the OFT baseline on a LeRobot dataset (truncated BPTT).
    Train(commands::TrainArgs),
    /// Merge a LoRA training checkpoint into a plain model checkpoint.
    Merge(commands::MergeArgs),
    /// Write a checkpoint in OpenVLA-OFT's layout, for the reference PyTorch code.
    Export(commands::ExportArgs),
    /// The built-in simulator.
    #[command(subcommand)]
    Sim(SimCommand),
    /// Inspect a LeRobot dataset.
    #[command(subcommand)]
    Data(DataCommand),
    /// Closed-loop evaluation of a checkpoint in the built-in simulator.
    Eval(commands::EvalArgs),
    /// Demonstrations -> four trained variants -> evaluation -> prune sweep -> report.
    Quickstart(commands::QuickstartArgs),
    /// Serve a checkpoint: openpi-compatible websocket, OFT `POST /act`, /healthz, /metrics.
    Serve(commands::ServeArgs),
}

#[derive(Subcommand)]
enum SimCommand {
    /// Write scripted-expert demonstrations as a LeRobot v3.0 dataset.
    Demos(commands::DemosArgs),
}

#[derive(Subcommand)]
enum DataCommand {
    /// What a dataset holds: episodes, frames, fps, tasks, features (video codecs).
    Info(commands::DataInfoArgs),
    /// Read the whole dataset and name every problem found (exit status 1 if any).
    Check(commands::DataCheckArgs),
    /// Decode speed of MP4 video files, frames/s on one thread, with each decoder this
    /// build has (rav1d for AV1; FFmpeg with the `ffmpeg` feature).
    DecodeBench(commands::DecodeBenchArgs),
}

/// Keeps the memory of freed tensors in the process for the next ones, instead of glibc's
/// default of returning large blocks to the system (blocks above its mmap threshold, and
/// the heap's free top past its trim threshold), which the next step's tensors of the same
/// sizes then fault back in page by page: in perf of the `small` preset's batched policy
/// step those faults cost about a tenth of its CPU time (docs/research-log.md, "Page
/// faults"). The process then holds its peak working set until it exits.
/// Tensors larger than 32 MiB (glibc's cap on the threshold) are still mapped and unmapped.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn keep_freed_memory() {
    // SAFETY: mallopt only sets allocator parameters; called before any other thread runs.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn keep_freed_memory() {}

fn main() -> anyhow::Result<()> {
    keep_freed_memory();
    let cli = Cli::parse();
    // The quickstart draws one progress bar over four trainings; their per-run info lines
    // (start, checkpoint written) would break it up, so they are hidden unless RUST_LOG
    // asks for them.
    let default_filter = match cli.command {
        Command::Quickstart(_) => "info,avavla_train=warn",
        _ => "info",
    };
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default_filter)),
        )
        .with_writer(std::io::stderr)
        .init();
    match cli.command {
        Command::Init(args) => commands::init(args),
        Command::Bench(args) => commands::bench(args),
        Command::Probe(args) => commands::probe(args),
        Command::Pretrain(args) => commands::pretrain(args),
        Command::Train(args) => commands::train(args),
        Command::Merge(args) => commands::merge(args),
        Command::Export(args) => commands::export(args),
        Command::Sim(SimCommand::Demos(args)) => commands::demos(args),
        Command::Data(DataCommand::Info(args)) => commands::data_info(args),
        Command::Data(DataCommand::Check(args)) => commands::data_check(args),
        Command::Data(DataCommand::DecodeBench(args)) => commands::decode_bench(args),
        Command::Eval(args) => commands::eval(args),
        Command::Quickstart(args) => commands::quickstart(args),
        Command::Serve(args) => commands::serve(args),
    }
}
