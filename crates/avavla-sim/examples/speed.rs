//! Env steps per second including rendering both cameras.
//!
//! `cargo run --release -p avavla-sim --example speed [-- IMAGE_SIZE [SUPERSAMPLE]]`

use avavla_sim::{measure_steps_per_second, SimConfig};

fn main() {
    let mut args = std::env::args().skip(1);
    let mut cfg = SimConfig::default();
    if let Some(s) = args.next().and_then(|s| s.parse().ok()) {
        cfg.image_size = s;
    }
    if let Some(s) = args.next().and_then(|s| s.parse().ok()) {
        cfg.supersample = s;
    }
    // Warm-up, then the measurement.
    measure_steps_per_second(&cfg, 2);
    let sps = measure_steps_per_second(&cfg, 30);
    println!(
        "{sps:.0} env steps/s (step + expert + 2 cameras at {0}x{0}, supersample {1}, one thread)",
        cfg.image_size, cfg.supersample
    );
}
