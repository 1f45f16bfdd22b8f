//! Write sample frames of every task as PNG files, to check legibility by eye.
//!
//! `cargo run --release -p avavla-sim --example render_samples -- OUT_DIR [SEED] [SIZE]`
//!
//! For each task it saves, side by side (third-person | wrist), the frames at t = 0
//! (cue visible), t = CUE_FRAMES (cue gone), a mid-episode frame and the last frame of
//! the expert's episode, each upscaled 4x, plus one contact sheet per task.

use avavla_sim::{record_expert_episode, SimConfig, TASKS};
use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let out = PathBuf::from(
        args.next()
            .ok_or("usage: render_samples OUT_DIR [SEED] [SIZE]")?,
    );
    let seed: u64 = args.next().map(|s| s.parse()).transpose()?.unwrap_or(0);
    let size: usize = args.next().map(|s| s.parse()).transpose()?.unwrap_or(64);
    std::fs::create_dir_all(&out)?;
    let cfg = SimConfig {
        image_size: size,
        ..SimConfig::default()
    };
    let scale = 4usize;
    for task in TASKS.iter() {
        let ep = record_expert_episode(task, seed, &cfg);
        let n = ep.frames.len();
        let picks = [0, task.cue_frames.min(n - 1), n / 2, n - 1];
        // Sheet: rows = picked frames, columns = cameras.
        let (w, h) = (
            2 * size * scale + scale,
            picks.len() * (size * scale + scale),
        );
        let mut sheet = image::RgbImage::new(w as u32, h as u32);
        for (r, &t) in picks.iter().enumerate() {
            for (c, img) in ep.frames[t].images.iter().enumerate() {
                for y in 0..size * scale {
                    for x in 0..size * scale {
                        let i = ((y / scale) * size + x / scale) * 3;
                        let px = image::Rgb([img[i], img[i + 1], img[i + 2]]);
                        let (sx, sy) = (
                            c * (size * scale + scale) + x,
                            r * (size * scale + scale) + y,
                        );
                        sheet.put_pixel(sx as u32, sy as u32, px);
                    }
                }
            }
        }
        let path = out.join(format!("{}_seed{}.png", task.name, seed));
        sheet.save(&path)?;
        println!(
            "{}: \"{}\" answer={} frames={} success={} rows t={:?} -> {}",
            task.name,
            ep.instruction,
            ep.answer,
            n,
            ep.success,
            picks,
            path.display()
        );
    }
    Ok(())
}
