//! Episode strips: the camera images of each policy step with omega^t drawn over them as a
//! heatmap (blue = weakened, red = enhanced), one row per camera, one column per step.

use std::path::Path;

use anyhow::Context;
use avavla_model::OmegaGrid;
use image::{Rgb, RgbImage};

/// Pixels per image pixel in the strip, so 32-64 px frames stay legible.
const UPSCALE: u32 = 3;
const GAP: u32 = 4;
/// Opacity of the heatmap over the image.
const HEAT_ALPHA: f32 = 0.4;

/// One policy step of an episode: HWC RGB images per camera and omega per camera.
pub struct StripFrame {
    pub images: Vec<Vec<u8>>,
    pub omega: Option<Vec<OmegaGrid>>,
}

/// Colour of omega on a blue-white-red scale over `[lo, hi]`.
fn colour(omega: f32, lo: f32, hi: f32) -> [f32; 3] {
    let t = ((omega - lo) / (hi - lo).max(1e-6)).clamp(0.0, 1.0);
    if t < 0.5 {
        let u = t / 0.5;
        [u, u, 1.0]
    } else {
        let u = (1.0 - t) / 0.5;
        [1.0, u, u]
    }
}

/// Writes the strip as PNG; `omega_range` is the score config's interval.
pub fn write_strip(
    path: &Path,
    frames: &[StripFrame],
    image_size: usize,
    omega_range: (f32, f32),
) -> anyhow::Result<()> {
    anyhow::ensure!(!frames.is_empty(), "no frames to draw");
    let cams = frames[0].images.len() as u32;
    let cell = image_size as u32 * UPSCALE;
    let width = frames.len() as u32 * (cell + GAP) + GAP;
    let height = cams * (cell + GAP) + GAP;
    let mut canvas = RgbImage::from_pixel(width, height, Rgb([255, 255, 255]));
    for (col, frame) in frames.iter().enumerate() {
        for (cam, img) in frame.images.iter().enumerate() {
            let grid = frame.omega.as_ref().map(|g| &g[cam]);
            let (x0, y0) = (
                GAP + col as u32 * (cell + GAP),
                GAP + cam as u32 * (cell + GAP),
            );
            for y in 0..cell {
                for x in 0..cell {
                    let (px, py) = ((x / UPSCALE) as usize, (y / UPSCALE) as usize);
                    let i = (py * image_size + px) * 3;
                    let mut rgb = [img[i] as f32, img[i + 1] as f32, img[i + 2] as f32];
                    if let Some(g) = grid {
                        let gr = py * g.rows / image_size;
                        let gc = px * g.cols / image_size;
                        let heat = colour(g.values[gr * g.cols + gc], omega_range.0, omega_range.1);
                        for c in 0..3 {
                            rgb[c] = (1.0 - HEAT_ALPHA) * rgb[c] + HEAT_ALPHA * 255.0 * heat[c];
                        }
                    }
                    canvas.put_pixel(x0 + x, y0 + y, Rgb(rgb.map(|v| v.round() as u8)));
                }
            }
        }
    }
    canvas
        .save(path)
        .with_context(|| format!("writing {}", path.display()))
}
