//! Throughput with rendering. Meaningful only in release mode:
//! `cargo test --release -p avavla-sim --test speed -- --ignored --nocapture`
//! (or `cargo run --release -p avavla-sim --example speed`).

use avavla_sim::{measure_steps_per_second, SimConfig};

#[test]
#[ignore]
fn env_steps_per_second_with_rendering() {
    let cfg = SimConfig::default();
    let sps = measure_steps_per_second(&cfg, 20);
    println!("env steps/s incl. both 64x64 cameras: {sps:.0}");
    if !cfg!(debug_assertions) {
        assert!(sps >= 2000.0, "{sps} steps/s");
    }
}
