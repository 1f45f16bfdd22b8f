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
    /// An RGB frame (`width` x `height`, HWC bytes) of any size -> the `size` x `size`
    /// frame the model normalises.
    pub fn apply(&self, pixels: &[u8], width: usize, height: usize) -> Vec<u8> {
        if self.center_crop {
            let cropped = center_crop(pixels, width, height, CROP_AREA, CROP_OUTPUT);
            resize_bicubic(&cropped, CROP_OUTPUT, CROP_OUTPUT, self.size, self.size)
        } else {
            resize_bicubic(pixels, width, height, self.size, self.size)
        }
    }
}

/// `tf.image.crop_and_resize` of the centred box holding `area` of the image, to `out` x
/// `out`, with the uint8 <-> float conversions of `center_crop_image`.
/// `pixels`: `w` x `h` RGB, HWC; returns `out` x `out` RGB.
pub fn center_crop(pixels: &[u8], w: usize, h: usize, area: f32, out: usize) -> Vec<u8> {
    let side = area.sqrt().clamp(0.0, 1.0);
    let lo = (1.0 - side) / 2.0;
    let hi = lo + side;
    let to_float = 1.0f32 / 255.0;
    let px = |y: usize, x: usize, c: usize| pixels[(y * w + x) * 3 + c] as f32 * to_float;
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
    let mut crop = Vec::with_capacity(out * out * 3);
    for &(top, bottom, fy) in &rows {
        for &(left, right, fx) in &cols {
            for c in 0..3 {
                let t = px(top, left, c) + (px(top, right, c) - px(top, left, c)) * fx;
                let b = px(bottom, left, c) + (px(bottom, right, c) - px(bottom, left, c)) * fx;
                let v = (t + (b - t) * fy).clamp(0.0, 1.0);
                crop.push((v * 255.5).clamp(0.0, 255.0) as u8);
            }
        }
    }
    crop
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

/// Pillow's `Image.resize((width, height), Image.BICUBIC)` of a `w0` x `h0` RGB image
/// (HWC bytes).
pub fn resize_bicubic(pixels: &[u8], w0: usize, h0: usize, width: usize, height: usize) -> Vec<u8> {
    let rows = if width == w0 {
        pixels.to_vec()
    } else {
        let coeffs = coefficients(w0, width);
        (0..h0)
            .flat_map(|y| {
                let row = &pixels[y * w0 * 3..(y + 1) * w0 * 3];
                coeffs.iter().flat_map(move |(min, k)| {
                    (0..3).map(move |c| tap(k, (*min..).map(|x| row[x * 3 + c])))
                })
            })
            .collect()
    };
    if height == h0 {
        return rows;
    }
    let rows = &rows;
    coefficients(h0, height)
        .iter()
        .flat_map(|(min, k)| {
            (0..width * 3).map(move |i| tap(k, (*min..).map(|y| rows[y * width * 3 + i])))
        })
        .collect()
}
