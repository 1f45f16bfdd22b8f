//! Episode strips: the camera images of each policy step with omega^t drawn over them as a
//! heatmap (blue = weakened, red = enhanced), one row per camera (labelled with its name),
//! one column per policy step (labelled `t=<env step>`: the frame index at which that
//! step's chunk was planned, 0, 8, 16, ... for chunks of 8), and under them the colour
//! scale with the ends and the middle of omega's interval and the range this episode's
//! omega actually took.
//!
//! Pixels are composed with `image`; the text is drawn with plotters' bitmap backend on
//! the same buffer, with the font family the other plots of the project use.

use std::path::Path;

use anyhow::Context;
use avavla_model::PatchGrid;
use avavla_train::plot::{register_font, FONT};
use image::{Rgb, RgbImage};
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

/// Frames are upscaled by a whole factor to at least this many pixels a side (5x for the
/// quickstart's 32 px), so that objects and heatmap patches can be told apart.
const MIN_CELL: u32 = 160;
const GAP: u32 = 4;
/// Width of the camera-name column, left of the frames.
const LABEL_W: u32 = 110;
/// Height of the step-label row, above the frames.
const HEADER_H: u32 = 26;
/// Height of the colour-scale area, under the frames (only with omega).
const SCALE_H: u32 = 56;
const BAR_W: u32 = 256;
const BAR_H: u32 = 14;
/// Room right of the bar for the episode's observed omega range.
const OBSERVED_W: u32 = 260;
const FONT_SIZE: u32 = 16;
/// Opacity of the heatmap over the image.
const HEAT_ALPHA: f32 = 0.4;

/// One policy step of an episode: the env step `t` it was planned at, HWC RGB images per
/// camera and omega per camera.
pub struct StripFrame {
    pub t: usize,
    pub images: Vec<Vec<u8>>,
    pub omega: Option<Vec<PatchGrid>>,
}

/// Colour of omega on a blue-white-red scale over `[lo, hi]`.
fn heat_rgb(omega: f32, (lo, hi): (f32, f32)) -> Rgb<u8> {
    let t = ((omega - lo) / (hi - lo).max(1e-6)).clamp(0.0, 1.0);
    let rgb = if t < 0.5 {
        let u = t / 0.5;
        [u, u, 1.0]
    } else {
        let u = (1.0 - t) / 0.5;
        [1.0, u, u]
    };
    Rgb(rgb.map(|c| (255.0 * c).round() as u8))
}

/// Where the parts of a strip go: frames upscaled to `cell` pixels, `pitch` apart.
struct Layout {
    image_size: usize,
    upscale: u32,
    cell: u32,
    pitch: u32,
    /// Bottom of the frame rows (the scale starts under it).
    frames_h: u32,
    width: u32,
    height: u32,
}

impl Layout {
    fn new(frames: usize, cameras: usize, image_size: usize, scale: bool) -> Self {
        let upscale = MIN_CELL.div_ceil(image_size as u32).max(1);
        let cell = image_size as u32 * upscale;
        let pitch = cell + GAP;
        let frames_w = LABEL_W + frames as u32 * pitch;
        let frames_h = HEADER_H + cameras as u32 * pitch;
        let (width, height) = if scale {
            (
                frames_w.max(LABEL_W + BAR_W + OBSERVED_W),
                frames_h + SCALE_H,
            )
        } else {
            (frames_w, frames_h)
        };
        Layout {
            image_size,
            upscale,
            cell,
            pitch,
            frames_h,
            width,
            height,
        }
    }

    /// Top-left corner of the frame of step column `col`, camera row `cam`.
    fn origin(&self, col: usize, cam: usize) -> (u32, u32) {
        (
            LABEL_W + col as u32 * self.pitch,
            HEADER_H + cam as u32 * self.pitch,
        )
    }

    /// Top of the colour bar.
    fn bar_y(&self) -> u32 {
        self.frames_h + 6
    }
}

/// Writes the strip as PNG. `cameras` names the rows (the order of `StripFrame::images`);
/// `omega_range` is the score config's interval, the colour scale (`None`: no heatmap and
/// no scale).
pub fn write_strip(
    path: &Path,
    frames: &[StripFrame],
    image_size: usize,
    cameras: &[&str],
    omega_range: Option<(f32, f32)>,
) -> anyhow::Result<()> {
    register_font();
    anyhow::ensure!(!frames.is_empty(), "no frames to draw");
    anyhow::ensure!(
        frames.iter().all(|f| f.images.len() == cameras.len()),
        "every frame needs one image per camera ({})",
        cameras.join(", ")
    );
    let layout = Layout::new(
        frames.len(),
        cameras.len(),
        image_size,
        omega_range.is_some(),
    );
    let mut canvas = RgbImage::from_pixel(layout.width, layout.height, Rgb([255, 255, 255]));
    for (col, frame) in frames.iter().enumerate() {
        for (cam, img) in frame.images.iter().enumerate() {
            let grid = omega_range.zip(frame.omega.as_ref().map(|g| &g[cam]));
            paint_frame(&mut canvas, &layout, layout.origin(col, cam), img, grid);
        }
    }
    if let Some((lo, hi)) = omega_range {
        for x in 0..BAR_W {
            let omega = lo + (hi - lo) * x as f32 / (BAR_W - 1) as f32;
            for y in 0..BAR_H {
                canvas.put_pixel(LABEL_W + x, layout.bar_y() + y, heat_rgb(omega, (lo, hi)));
            }
        }
    }
    let mut buffer = canvas.into_raw();
    draw_labels(&mut buffer, &layout, frames, cameras, omega_range)?;
    RgbImage::from_raw(layout.width, layout.height, buffer)
        .context("strip buffer has the wrong size")?
        .save(path)
        .with_context(|| format!("writing {}", path.display()))
}

/// Paints one camera image, upscaled, at `(x0, y0)`, with omega's heatmap over it when
/// `grid` holds the colour scale's interval and the camera's scores.
fn paint_frame(
    canvas: &mut RgbImage,
    layout: &Layout,
    (x0, y0): (u32, u32),
    img: &[u8],
    grid: Option<((f32, f32), &PatchGrid)>,
) {
    let (size, upscale) = (layout.image_size, layout.upscale);
    for y in 0..layout.cell {
        for x in 0..layout.cell {
            let (px, py) = ((x / upscale) as usize, (y / upscale) as usize);
            let i = (py * size + px) * 3;
            let mut rgb = [img[i] as f32, img[i + 1] as f32, img[i + 2] as f32];
            if let Some((range, g)) = grid {
                let gr = py * g.rows / size;
                let gc = px * g.cols / size;
                let heat = heat_rgb(g.values[gr * g.cols + gc], range).0;
                for c in 0..3 {
                    rgb[c] = (1.0 - HEAT_ALPHA) * rgb[c] + HEAT_ALPHA * heat[c] as f32;
                }
            }
            canvas.put_pixel(x0 + x, y0 + y, Rgb(rgb.map(|v| v.round() as u8)));
        }
    }
}

/// Draws the text over the painted `buffer`: step and camera labels, the scale's ticks
/// and the episode's observed omega range.
fn draw_labels(
    buffer: &mut [u8],
    layout: &Layout,
    frames: &[StripFrame],
    cameras: &[&str],
    omega_range: Option<(f32, f32)>,
) -> anyhow::Result<()> {
    let root =
        BitMapBackend::with_buffer(buffer, (layout.width, layout.height)).into_drawing_area();
    let text = |s: &str, (x, y): (u32, u32), h: HPos| {
        let style = (FONT, FONT_SIZE)
            .into_font()
            .color(&BLACK)
            .pos(Pos::new(h, VPos::Center));
        root.draw(&Text::new(s.to_string(), (x as i32, y as i32), style))
    };
    let cell = layout.cell;
    text("env step", (LABEL_W - GAP, HEADER_H / 2), HPos::Right)?;
    for (col, frame) in frames.iter().enumerate() {
        let (x0, _) = layout.origin(col, 0);
        text(
            &format!("t={}", frame.t),
            (x0 + cell / 2, HEADER_H / 2),
            HPos::Center,
        )?;
    }
    for (cam, name) in cameras.iter().enumerate() {
        let (_, y0) = layout.origin(0, cam);
        text(name, (GAP, y0 + cell / 2), HPos::Left)?;
    }
    if let Some((lo, hi)) = omega_range {
        let bar_y = layout.bar_y();
        text("omega", (GAP, bar_y + BAR_H / 2), HPos::Left)?;
        let ticks_y = bar_y + BAR_H + 12;
        for (value, x) in [
            (lo, LABEL_W),
            ((lo + hi) / 2.0, LABEL_W + BAR_W / 2),
            (hi, LABEL_W + BAR_W - 1),
        ] {
            text(&format!("{value:.2}"), (x, ticks_y), HPos::Center)?;
        }
        let note = match observed_range(frames) {
            Some((a, b)) => format!("this episode: {a:.2} .. {b:.2}"),
            None => "this episode: no omega".to_string(),
        };
        text(&note, (LABEL_W + BAR_W + 16, bar_y + BAR_H / 2), HPos::Left)?;
    }
    root.present()?;
    Ok(())
}

/// The smallest and largest omega of an episode's frames (none without omega).
fn observed_range(frames: &[StripFrame]) -> Option<(f32, f32)> {
    frames
        .iter()
        .filter_map(|f| f.omega.as_ref())
        .flatten()
        .flat_map(|g| g.values.iter().copied())
        .fold(None, |acc: Option<(f32, f32)>, v| {
            Some(acc.map_or((v, v), |(a, b)| (a.min(v), b.max(v))))
        })
}
