//! Training step time and peak memory of the `small` preset, full AVA-VLA against the
//! OpenVLA-OFT baseline (use_ava = false, state_init = false), on the same windows.
//!
//! `cargo run --release -p avavla-train --example step_time [-- STEPS [BATCH [ROUNDS]]]`
//!
//! Records a few simulator episodes (64x64) as a LeRobot dataset, then runs each variant
//! in its own child process (so each peak RSS, VmHWM, is that variant's alone) through the
//! real trainer: `1 + STEPS` optimiser steps of batch BATCH (default 8), T = 4, the first
//! one discarded as warm-up, ROUNDS times alternating the variants (default 1) so that a
//! change in the machine's load shows up in both. A step is everything the trainer does per optimiser step:
//! model rebuild, batch assembly, the unrolled forward and the per-segment backward
//! passes, clipping and AdamW.

use std::path::Path;
use std::process::Command;

use avavla_data::{Dataset, FeatureMap};
use avavla_sim::dataset::{add_episode, dataset_writer};
use avavla_sim::{record_expert_episode, SimConfig, Suite};
use avavla_train::{train_dataset, TrainConfig, TrainOptions};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.first().map(String::as_str) == Some("--variant") {
        return child(
            &args[1],
            Path::new(&args[2]),
            args[3].parse()?,
            args[4].parse()?,
        );
    }
    let steps: usize = args.first().map(|s| s.parse()).transpose()?.unwrap_or(3);
    let batch: usize = args.get(1).map(|s| s.parse()).transpose()?.unwrap_or(8);
    let rounds: usize = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(1);
    let tmp = tempfile::tempdir()?;
    let data = tmp.path().join("sim64");
    record_dataset(&data, 4)?;
    println!(
        "small preset, batch {batch}, T = 4, detach after 2, {} threads, {steps} timed steps each",
        std::thread::available_parallelism().map_or(1, |n| n.get())
    );
    println!(
        "{:<30} {:>13} {:>12} {:>14}",
        "variant", "step s (mean)", "step s (min)", "peak RSS MiB"
    );
    for variant in (0..rounds).flat_map(|_| ["ava", "oft"]) {
        let out = Command::new(std::env::current_exe()?)
            .args(["--variant", variant])
            .arg(&data)
            .args([steps.to_string(), batch.to_string()])
            .output()?;
        if !out.status.success() {
            return Err(format!("{variant}: {}", String::from_utf8_lossy(&out.stderr)).into());
        }
        print!("{}", String::from_utf8_lossy(&out.stdout));
    }
    Ok(())
}

fn record_dataset(dir: &Path, episodes: usize) -> Result<(), Box<dyn std::error::Error>> {
    let sim = SimConfig::default();
    let mut writer = dataset_writer(dir, sim.image_size)?;
    let tasks = Suite::Mdp.tasks();
    for e in 0..episodes {
        let ep = record_expert_episode(&tasks[e % tasks.len()], e as u64, &sim);
        add_episode(&mut writer, ep)?;
    }
    writer.finish()?;
    Ok(())
}

fn child(
    variant: &str,
    data: &Path,
    steps: usize,
    batch: usize,
) -> Result<(), Box<dyn std::error::Error>> {
    let overrides = match variant {
        "ava" => "",
        _ => "use_ava = false\nstate_init = false\n",
    };
    let text = format!(
        "steps = {}\nbatch_size = {batch}\ncheckpoint_every = 0\nlog_every = 1000\n\
         [model]\npreset = \"small\"\n{overrides}",
        steps + 1
    );
    let cfg = TrainConfig::from_toml(&text, "step_time")?;
    let dataset = Dataset::open(data, &FeatureMap::default())?;
    let tmp = tempfile::tempdir()?;
    let mut times = Vec::new();
    let mut record = |m: &avavla_train::Metrics| times.push(1.0 / m.steps_per_s);
    let opts = TrainOptions {
        quiet: true,
        ..TrainOptions::default()
    };
    let summary = train_dataset(&cfg, &dataset, tmp.path(), &opts, Some(&mut record))?;
    let timed = &times[1..];
    let mean = timed.iter().sum::<f64>() / timed.len() as f64;
    let min = timed.iter().copied().fold(f64::INFINITY, f64::min);
    let label = match variant {
        "ava" => "AVA-VLA (use_ava, state_init)",
        _ => "OFT baseline",
    };
    println!(
        "{label:<30} {mean:>13.2} {min:>12.2} {:>14.0}   ({} parameters)",
        peak_rss_mib(),
        summary.trained_parameters
    );
    Ok(())
}

/// VmHWM of this process, in MiB.
fn peak_rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|kb| kb.parse::<f64>().ok())
        })
        .map_or(f64::NAN, |kb| kb / 1024.0)
}
