//! The Rust side of `benches/side_by_side.sh` at the tiny preset, so that the benchmark
//! keeps working without torch: `avavla bench --json` prints the rows and fields the
//! script reads, and the script's training-step configs run through `avavla train` and
//! log the `steps_per_s` it takes its median from. Timings are printed, not asserted.

use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;

fn avavla() -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_avavla"));
    cmd.env("RAYON_NUM_THREADS", "1");
    cmd
}

fn run(cmd: &mut Command) -> String {
    let out = cmd.output().expect("avavla runs");
    assert!(
        out.status.success(),
        "{cmd:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).expect("utf-8 output")
}

fn benches_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../benches")
}

#[test]
fn bench_json_has_the_rows_side_by_side_reads() {
    let text = run(avavla().args(["bench", "--preset", "tiny", "--iters", "1", "--json"]));
    let report: Value = serde_json::from_str(&text).expect("one JSON object");
    assert_eq!(report["preset"], "tiny");
    assert_eq!(report["dtype"], "f32", "the default --dtype");
    assert!(report["gemm_peak_gflops"].as_f64().unwrap() > 0.0);
    assert!(report["packed_weights"].is_boolean());
    assert!(report["ava_over_oft"].as_f64().unwrap() > 0.0);
    assert!(
        report["host"]["logical_cpus"].as_u64().unwrap() >= 1,
        "the host"
    );
    assert!(report["host"]["simd"].is_array() && report["host"]["caches"].is_array());
    let rows = report["rows"].as_array().expect("rows");
    let key = |r: &Value| {
        (
            r["ava"].as_bool().unwrap(),
            r["prune_ratio"].as_f64().unwrap(),
        )
    };
    let keys: Vec<_> = rows.iter().map(key).collect();
    assert_eq!(
        keys,
        [
            (true, 0.0),
            (true, 0.5),
            (true, 0.7),
            (true, 0.9),
            (false, 0.0)
        ],
        "the rows benches/torch_peer.py pairs with, in its order"
    );
    for r in rows {
        assert!(r["step_ms_median"].as_f64().unwrap() > 0.0, "{r}");
        assert!(r["achieved_gflops"].as_f64().unwrap() > 0.0, "{r}");
        println!("{r}");
    }
    // Pruning removes visual tokens, so each ratio's step does fewer FLOPs than the last.
    let gflops: Vec<f64> = rows[..4]
        .iter()
        .map(|r| r["gflops_per_step"].as_f64().unwrap())
        .collect();
    assert!(gflops.windows(2).all(|w| w[1] < w[0]), "{gflops:?}");

    // The batched rows (side_by_side's serving table): two episodes per step do twice the
    // work of one, row for row.
    let text = run(avavla().args([
        "bench", "--preset", "tiny", "--iters", "1", "--json", "--batch", "2",
    ]));
    let batched: Value = serde_json::from_str(&text).expect("one JSON object");
    for (one, two) in rows.iter().zip(batched["rows"].as_array().expect("rows")) {
        assert_eq!(
            (one["batch"].as_u64(), two["batch"].as_u64()),
            (Some(1), Some(2))
        );
        let ratio =
            two["gflops_per_step"].as_f64().unwrap() / one["gflops_per_step"].as_f64().unwrap();
        assert!((ratio - 2.0).abs() < 1e-6, "{one} / {two}");
    }
}

/// `benches/NAME` with the preset swapped for `tiny` and `steps` shortened.
fn tiny_copy(name: &str, dir: &Path, steps: usize) -> PathBuf {
    let text = std::fs::read_to_string(benches_dir().join(name)).unwrap();
    assert!(text.contains("preset = \""), "{name} names a preset");
    let text: String = text
        .lines()
        .map(|l| match l.split('=').next().map(str::trim) {
            Some("preset") => "preset = \"tiny\"".to_string(),
            Some("steps") => format!("steps = {steps}"),
            Some("log_every") => "log_every = 1".to_string(),
            _ => l.to_string(),
        })
        .collect::<Vec<_>>()
        .join("\n");
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn the_training_step_configs_train_and_log_their_rate() {
    let dir = tempfile::tempdir().unwrap();
    let demos = dir.path().join("demos");
    run(avavla()
        .args(["sim", "demos", "--episodes", "28", "--out"])
        .arg(&demos));
    for name in ["train_step.toml", "train_step_small.toml"] {
        let config = tiny_copy(name, dir.path(), 3);
        let out = dir.path().join(name.replace(".toml", ""));
        run(avavla()
            .args(["train", "--config"])
            .arg(&config)
            .arg("--data")
            .arg(&demos)
            .arg("--out")
            .arg(&out));
        let metrics = std::fs::read_to_string(out.join("metrics.jsonl")).unwrap();
        let rates: Vec<f64> = metrics
            .lines()
            .map(|l| {
                serde_json::from_str::<Value>(l).unwrap()["steps_per_s"]
                    .as_f64()
                    .unwrap()
            })
            .collect();
        assert_eq!(rates.len(), 3, "{name}: one line per step");
        assert!(rates.iter().all(|&r| r > 0.0), "{name}: {rates:?}");
        println!("{name} at tiny: {rates:?} steps/s");
    }
}
