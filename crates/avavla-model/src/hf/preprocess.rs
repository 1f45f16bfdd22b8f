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
//! Before these, a frame that is not 224 x 224 goes through `resize_image_for_policy`
//! ([`resize_for_policy`]), as `prepare_images_for_vla` does (LIBERO's client applies it
//! too, to its 256 x 256 renders): a JPEG round trip (TensorFlow's libjpeg-turbo: quality
//! 95, 4:2:0, decoded with the fast integer IDCT) and TensorFlow's Lanczos-3 resize with
//! antialiasing, rounded half to even.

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
    pub fn apply(&self, pixels: &[u8], width: usize, height: usize) -> Result<Vec<u8>, String> {
        if (width, height) != (CROP_OUTPUT, CROP_OUTPUT) {
            let frame = resize_for_policy(pixels, width, height, CROP_OUTPUT)?;
            return self.apply(&frame, CROP_OUTPUT, CROP_OUTPUT);
        }
        Ok(if self.center_crop {
            let cropped = center_crop(pixels, width, height, CROP_AREA, CROP_OUTPUT);
            resize_bicubic(&cropped, CROP_OUTPUT, CROP_OUTPUT, self.size, self.size)
        } else {
            resize_bicubic(pixels, width, height, self.size, self.size)
        })
    }
}

/// OpenVLA-OFT's `resize_image_for_policy`: `tf.image.encode_jpeg` (quality 95, 4:2:0) and
/// `tf.io.decode_image` of an RGB frame (`w` x `h`, HWC), then
/// `tf.image.resize(..., (size, size), "lanczos3", antialias=True)`, `tf.round`, clip to
/// uint8. Errors name what the JPEG codec refused.
pub fn resize_for_policy(
    pixels: &[u8],
    w: usize,
    h: usize,
    size: usize,
) -> Result<Vec<u8>, String> {
    let decoded = jpeg_round_trip(pixels, w, h)?;
    let rows = lanczos_spans(h, size);
    let cols = lanczos_spans(w, size);
    Ok(scale_and_translate(&decoded, (w, h), &rows, &cols)
        .into_iter()
        .map(|v| v.round_ties_even().clamp(0.0, 255.0) as u8)
        .collect())
}

/// The JPEG round trip of [`resize_for_policy`] with libjpeg-turbo's codec (the mozjpeg
/// fork with its libjpeg-turbo defaults), set as TensorFlow sets it: the encoder's libjpeg
/// defaults at quality 95 (which give the same bytes as TensorFlow's past the header), the
/// decoder with `JDCT_IFAST` (TensorFlow's default `dct_method`) and fancy upsampling.
/// libjpeg reports errors by unwinding, which is caught here.
fn jpeg_round_trip(pixels: &[u8], w: usize, h: usize) -> Result<Vec<u8>, String> {
    if pixels.len() != w * h * 3 || w == 0 || h == 0 {
        return Err(format!(
            "a {w} x {h} RGB frame needs {} bytes, found {}",
            w * h * 3,
            pixels.len()
        ));
    }
    let run = || -> std::io::Result<Vec<u8>> {
        let mut comp = mozjpeg::Compress::new(mozjpeg::ColorSpace::JCS_RGB);
        comp.set_fastest_defaults();
        comp.set_size(w, h);
        comp.set_quality(95.0);
        let mut started = comp.start_compress(Vec::new())?;
        started.write_scanlines(pixels)?;
        let jpeg = started.finish()?;
        let mut dec = mozjpeg::Decompress::new_mem(&jpeg)?;
        dec.dct_method(mozjpeg::DctMethod::IntegerFast);
        dec.do_fancy_upsampling(true);
        let mut started = dec.rgb()?;
        let out = started.read_scanlines::<u8>()?;
        started.finish()?;
        Ok(out)
    };
    match std::panic::catch_unwind(run) {
        Ok(Ok(out)) => Ok(out),
        Ok(Err(e)) => Err(format!("JPEG round trip: {e}")),
        Err(_) => Err("JPEG round trip: libjpeg refused the frame".to_string()),
    }
}

/// TensorFlow's Lanczos-3 kernel (`sampling_kernels.h`, in f32).
fn lanczos3(x: f32) -> f32 {
    // TensorFlow's `constexpr float kPI = 3.14159265359`, the same f32 as this one.
    const PI: f32 = std::f32::consts::PI;
    const RADIUS: f32 = 3.0;
    let x = x.abs();
    if x > RADIUS {
        return 0.0;
    }
    if x <= 1e-3 {
        return 1.0;
    }
    RADIUS * (PI * x).sin() * (PI * x / RADIUS).sin() / (PI * PI * x * x)
}

/// `scale_and_translate_op.cc::ComputeSpansCore` for Lanczos-3 with antialiasing and no
/// translation: for each of `out` outputs, the first input index and the normalised f32
/// weights from there.
fn lanczos_spans(input: usize, out: usize) -> Vec<(usize, Vec<f32>)> {
    let scale = out as f32 / input as f32;
    // `const float inv_scale = 1.0 / scale;`: a double division rounded to float.
    let inv_scale = (1.0 / scale as f64) as f32;
    let kernel_scale = inv_scale.max(1.0);
    let radius = 3.0 * kernel_scale;
    let last = input as i64 - 1;
    (0..out)
        .map(|x| {
            let sample = (x as f32 + 0.5) * inv_scale;
            let start = ((sample - radius - 0.5).ceil() as i64).clamp(0, last);
            let end = ((sample + radius - 0.5).floor() as i64).clamp(0, last) + 1;
            let weights: Vec<f32> = (start..end)
                .map(|src| lanczos3((src as f32 + 0.5 - sample) * (1.0 / kernel_scale)))
                .collect();
            let total: f32 = weights.iter().fold(0.0, |a, &w| a + w);
            let norm = if total.abs() >= 1000.0 * f32::MIN_POSITIVE {
                1.0 / total
            } else {
                0.0
            };
            (start as usize, weights.iter().map(|w| w * norm).collect())
        })
        .collect()
}

/// `GatherRows` then `GatherColumns` of `scale_and_translate_op.cc`: an RGB frame (`w` x
/// `h`) resized with the row and column spans, accumulated in f32 in TensorFlow's order.
fn scale_and_translate(
    pixels: &[u8],
    (w, _h): (usize, usize),
    rows: &[(usize, Vec<f32>)],
    cols: &[(usize, Vec<f32>)],
) -> Vec<f32> {
    let row_len = w * 3;
    let mut inter = vec![0f32; rows.len() * row_len];
    for (y, (start, weights)) in rows.iter().enumerate() {
        let out = &mut inter[y * row_len..(y + 1) * row_len];
        for (k, &wt) in weights.iter().enumerate() {
            let src = &pixels[(start + k) * row_len..(start + k + 1) * row_len];
            for (o, &p) in out.iter_mut().zip(src) {
                *o += wt * p as f32;
            }
        }
    }
    let mut out = vec![0f32; rows.len() * cols.len() * 3];
    for y in 0..rows.len() {
        let src = &inter[y * row_len..(y + 1) * row_len];
        for (x, (start, weights)) in cols.iter().enumerate() {
            let px = &mut out[(y * cols.len() + x) * 3..][..3];
            for (k, &wt) in weights.iter().enumerate() {
                for (c, o) in px.iter_mut().enumerate() {
                    *o += wt * src[(start + k) * 3 + c];
                }
            }
        }
    }
    out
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
