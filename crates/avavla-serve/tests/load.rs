//! Loopback load test: N concurrent episodes x S steps against the `tiny` preset, with
//! dynamic batching (window 3 ms, max batch 32) and without (max batch 1); prints p50 /
//! p99 request latency and throughput. The full run (32 x 50) is `#[ignore]`d:
//! `cargo test --release -p avavla-serve --test load -- --ignored --nocapture`; a small
//! version runs with the normal tests. Traffic goes to 127.0.0.1 only and every loop is
//! bounded in count and time.

mod common;

use std::time::{Duration, Instant};

use avavla_serve::ServerConfig;
use common::*;

struct Run {
    latencies_ms: Vec<f64>,
    wall: Duration,
    model_calls: f64,
}

async fn run(episodes: usize, steps: usize, max_batch: usize, window_ms: f64) -> Run {
    let cfg = ServerConfig {
        max_batch,
        batch_window_ms: window_ms,
        max_sessions: episodes.max(1),
        ..ServerConfig::default()
    };
    let srv = TestServer::start(tiny_model(), Some(test_stats()), cfg).await;
    // Observations are prepared up front so the clients measure the server, not themselves.
    let frames: Vec<Vec<Vec<u8>>> = (0..episodes)
        .map(|e| {
            let prompt = [
                "put the red block in the bowl",
                "open the top drawer",
                "pick up the block",
            ][e % 3];
            episode(1000 + e as u64, steps, 32, prompt)
                .iter()
                .map(|o| obs_frame(o, vec![]))
                .collect()
        })
        .collect();
    let start = Instant::now();
    let tasks: Vec<_> = frames
        .into_iter()
        .map(|frames| {
            let url = srv.url();
            tokio::spawn(async move {
                let (mut ws, _) = connect(&url).await;
                let mut lat = Vec::with_capacity(frames.len());
                for f in frames {
                    let t = Instant::now();
                    step_ok(&mut ws, f).await;
                    lat.push(t.elapsed().as_secs_f64() * 1e3);
                }
                let _ = ws.close(None).await;
                lat
            })
        })
        .collect();
    let mut latencies_ms = Vec::new();
    for t in tasks {
        latencies_ms.extend(
            tokio::time::timeout(Duration::from_secs(300), t)
                .await
                .expect("load run bounded")
                .unwrap(),
        );
    }
    let wall = start.elapsed();
    let (_, m) = http(srv.addr, "GET", "/metrics", None).await;
    let model_calls = metric(&m, "avavla_batch_size_count").unwrap_or(0.0);
    srv.stop().await;
    Run {
        latencies_ms,
        wall,
        model_calls,
    }
}

fn pct(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn report(name: &str, r: &mut Run) -> f64 {
    r.latencies_ms.sort_by(f64::total_cmp);
    let n = r.latencies_ms.len();
    let tput = n as f64 / r.wall.as_secs_f64();
    println!(
        "{name:>12}: {n} steps in {:.2} s = {tput:.1} steps/s; latency p50 {:.1} ms, p99 {:.1} ms; {} model calls (mean batch {:.1})",
        r.wall.as_secs_f64(),
        pct(&r.latencies_ms, 0.5),
        pct(&r.latencies_ms, 0.99),
        r.model_calls,
        n as f64 / r.model_calls.max(1.0)
    );
    tput
}

async fn compare(episodes: usize, steps: usize) -> (f64, f64) {
    let mut batched = run(episodes, steps, 32, 3.0).await;
    let mut single = run(episodes, steps, 1, 0.0).await;
    println!("load: {episodes} concurrent episodes x {steps} steps, tiny preset, loopback");
    let tb = report("batched", &mut batched);
    let ts = report("max batch 1", &mut single);
    assert!(
        batched.model_calls < (episodes * steps) as f64,
        "batching never grouped requests"
    );
    assert_eq!(single.model_calls, (episodes * steps) as f64);
    (tb, ts)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn load_smoke() {
    compare(8, 6).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "32 x 50 steps twice; run with --release -- --ignored --nocapture"]
async fn load_32_episodes_x_50_steps() {
    let (batched, single) = compare(32, 50).await;
    println!("batching speed-up: {:.2}x", batched / single);
}
