//! OpenVLA-OFT's image pre-processing at inference, value for value:
//!
//! 1. the optional center crop of `experiments/robot/openvla_utils.py::center_crop_image`:
//!    90 % of the area (`sqrt(0.9)` of each side) cut from the middle and resized back to
//!    224 x 224 by TensorFlow's `tf.image.crop_and_resize` (bilinear, float32 arithmetic,
//!    uint8 -> [0, 1] as `x * (1 / 255)` and back as `trunc(clip(x) * 255.5)`);
//! 2. the processor's `resize-naive` resize to the model's input size with Pillow's bicubic
//!    filter (`Image.resize(..., BICUBIC)`: separable, horizontal pass first, coefficients in
//!    22-bit fixed point, each pass rounded to 8 bits);
//! 3. the per-branch normalisation, done by the model itself ([`crate::vit`]).
//!
//! Not reproduced: frames that are not 224 x 224 go through a JPEG round trip and a Lanczos
//! resize in the reference (`resize_image_for_policy`, which LIBERO's client also applies
//! before sending); here they are cropped or resized from their own size.

use crate::error::{ModelError, Result};
use crate::policy::CameraImage;

/// `OPENVLA_IMAGE_SIZE`: the frame size the reference's crop works at and returns.
pub const CROP_OUTPUT: usize = 224;
/// The center crop's share of the image area.
pub const CROP_AREA: f32 = 0.9;

/// The inference pre-processing of an OFT checkpoint's camera frames.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImagePipeline {
    /// Center crop ([`center_crop`]) first: on for models trained with random crops
    /// (OFT's LIBERO runs), as the evaluation's `center_crop` flag.
    pub center_crop: bool,
    /// The model's input size.
    pub size: usize,
}

impl ImagePipeline {
    /// An RGB frame of any size -> the `size` x `size` frame the model normalises.
    pub fn apply(&self, img: &CameraImage) -> Result<CameraImage> {
        check_rgb(img)?;
        let img = if self.center_crop {
            center_crop(img, CROP_AREA, CROP_OUTPUT)
        } else {
            img.clone()
        };
        Ok(resize_bicubic(&img, self.size, self.size))
    }
}

fn check_rgb(img: &CameraImage) -> Result<()> {
    let want = img.width * img.height * 3;
    if img.channels != 3 || img.pixels.len() != want || img.width == 0 || img.height == 0 {
        return Err(ModelError::Observation(format!(
            "expected a non-empty RGB image ({}x{}x3 = {want} bytes), found {} channels and {} bytes",
            img.height,
            img.width,
            img.channels,
            img.pixels.len()
        )));
    }
    Ok(())
}

/// `tf.image.crop_and_resize` of the centred box holding `area` of the image, to `out` x
/// `out`, with the uint8 <-> float conversions of `center_crop_image`.
pub fn center_crop(img: &CameraImage, area: f32, out: usize) -> CameraImage {
    let side = area.sqrt().clamp(0.0, 1.0);
    let lo = (1.0 - side) / 2.0;
    let hi = lo + side;
    let (h, w) = (img.height, img.width);
    let to_float = 1.0f32 / 255.0;
    let px = |y: usize, x: usize, c: usize| img.pixels[(y * w + x) * 3 + c] as f32 * to_float;
    // (source coordinate, lower index, upper index, fraction) of every output row or column.
    let taps = |n: usize| -> Vec<(usize, usize, f32)> {
        let scale = if out > 1 {
            (hi - lo) * (n - 1) as f32 / (out - 1) as f32
        } else {
            0.0
        };
        (0..out)
            .map(|i| {
                let at = if out > 1 {
                    lo * (n - 1) as f32 + i as f32 * scale
                } else {
                    0.5 * (lo + hi) * (n - 1) as f32
                };
                let a = at.floor();
                (a as usize, at.ceil() as usize, at - a)
            })
            .collect()
    };
    let (rows, cols) = (taps(h), taps(w));
    let mut pixels = Vec::with_capacity(out * out * 3);
    for &(top, bottom, fy) in &rows {
        for &(left, right, fx) in &cols {
            for c in 0..3 {
                let t = px(top, left, c) + (px(top, right, c) - px(top, left, c)) * fx;
                let b = px(bottom, left, c) + (px(bottom, right, c) - px(bottom, left, c)) * fx;
                let v = (t + (b - t) * fy).clamp(0.0, 1.0);
                pixels.push((v * 255.5).clamp(0.0, 255.0) as u8);
            }
        }
    }
    CameraImage {
        width: out,
        height: out,
        channels: 3,
        pixels,
    }
}

/// Pillow's fixed-point precision for 8-bit images.
const PRECISION_BITS: u32 = 32 - 8 - 2;

/// Pillow's bicubic kernel (a = -0.5), support 2.
fn bicubic(x: f64) -> f64 {
    const A: f64 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * A
    } else {
        0.0
    }
}

/// Pillow's `precompute_coeffs` + `normalize_coeffs_8bpc`: for each output index the first
/// input index and the fixed-point weights of the inputs from there.
fn coefficients(in_size: usize, out_size: usize) -> Vec<(usize, Vec<i32>)> {
    let scale = in_size as f64 / out_size as f64;
    let filter_scale = scale.max(1.0);
    let support = 2.0 * filter_scale;
    (0..out_size)
        .map(|i| {
            let center = (i as f64 + 0.5) * scale;
            let min = ((center - support + 0.5) as i64).max(0) as usize;
            let max = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
            let w: Vec<f64> = (min..max)
                .map(|x| bicubic((x as f64 - center + 0.5) / filter_scale))
                .collect();
            let sum: f64 = w.iter().sum();
            let one = (1u32 << PRECISION_BITS) as f64;
            let fixed = w
                .iter()
                .map(|&v| {
                    let v = if sum != 0.0 { v / sum } else { v };
                    if v < 0.0 {
                        (-0.5 + v * one) as i32
                    } else {
                        (0.5 + v * one) as i32
                    }
                })
                .collect();
            (min, fixed)
        })
        .collect()
}

/// One output value of a pass: the weighted taps, rounded and clipped to 8 bits.
fn tap(weights: &[i32], values: impl Iterator<Item = u8>) -> u8 {
    let acc = weights
        .iter()
        .zip(values)
        .fold(1i32 << (PRECISION_BITS - 1), |s, (&k, v)| s + v as i32 * k);
    (acc >> PRECISION_BITS).clamp(0, 255) as u8
}

/// Pillow's `Image.resize((w, h), Image.BICUBIC)` of an RGB image.
pub fn resize_bicubic(img: &CameraImage, width: usize, height: usize) -> CameraImage {
    if (img.width, img.height) == (width, height) {
        return img.clone();
    }
    let (w0, h0) = (img.width, img.height);
    let mut rows = img.pixels.clone();
    if width != w0 {
        let coeffs = coefficients(w0, width);
        rows = (0..h0)
            .flat_map(|y| {
                let row = &img.pixels[y * w0 * 3..(y + 1) * w0 * 3];
                coeffs.iter().flat_map(move |(min, k)| {
                    (0..3).map(move |c| tap(k, (*min..).map(|x| row[x * 3 + c])))
                })
            })
            .collect();
    }
    let mut pixels = rows.clone();
    if height != h0 {
        let coeffs = coefficients(h0, height);
        let rows = &rows;
        pixels = coeffs
            .iter()
            .flat_map(|(min, k)| {
                (0..width * 3).map(move |i| tap(k, (*min..).map(|y| rows[y * width * 3 + i])))
            })
            .collect();
    }
    CameraImage {
        width,
        height,
        channels: 3,
        pixels,
    }
}
