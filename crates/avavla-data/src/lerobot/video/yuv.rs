//! 8-bit YUV 4:2:0 -> RGB24 as FFmpeg's swscale converts a `yuv420p` frame to `rgb24` at
//! the same size, which is what lerobot's decoders (torchcodec, PyAV) hand back: BT.601
//! coefficients with limited-range luma (swscale's defaults: the frame's own colour
//! metadata is not consulted), chroma taken from the 2x2 block a pixel lies in (no
//! interpolation), and 16-bit fixed-point arithmetic with the rounding of swscale's x86
//! converter (`yuv2rgb_fn` in `libswscale/x86/yuv_2_rgb.asm`, used on every x86-64 CPU).
//!
//! Written here rather than taken from a crate because the point is to reproduce swscale's
//! integer rounding exactly, which general-purpose converters do not promise; the frames
//! lerobot returned for the committed fixtures are the test (`tests/it/video.rs`).

/// The planes of one decoded frame.
pub struct Planes<'a> {
    pub y: &'a [u8],
    pub y_stride: usize,
    pub u: &'a [u8],
    pub v: &'a [u8],
    pub uv_stride: usize,
}

/// swscale's fixed-point conversion constants (`ff_yuv2rgb_c_init_tables`): the 16.16
/// coefficients scaled by 2^13 and rounded to 16 bits, for `pmulhw`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Coefficients {
    y: i16,
    y_offset: i16,
    v_to_r: i16,
    u_to_b: i16,
    u_to_g: i16,
    v_to_g: i16,
}

/// `ff_yuv2rgb_coeffs[SWS_CS_DEFAULT]` (ITU-R BT.601): V->R, U->B, U->G, V->G in 16.16.
const BT601: [i64; 4] = [104_597, 132_201, 25_675, 53_279];

/// swscale's `roundToInt16`.
fn round_to_i16(f: i64) -> i16 {
    let r = (f + (1 << 15)) >> 16;
    r.clamp(-0x8000, 0x7FFF) as i16
}

impl Coefficients {
    /// Limited range (luma 16..235), default contrast, saturation and brightness.
    fn limited_bt601() -> Self {
        let cy = (1i64 << 16) * 255 / 219;
        let oy = 16i64 << 16;
        let [v_to_r, u_to_b, u_to_g, v_to_g] = BT601;
        Coefficients {
            y: round_to_i16(cy << 13),
            y_offset: round_to_i16(oy << 3),
            v_to_r: round_to_i16(v_to_r << 13),
            u_to_b: round_to_i16(u_to_b << 13),
            u_to_g: round_to_i16(-u_to_g << 13),
            v_to_g: round_to_i16(-v_to_g << 13),
        }
    }
}

/// `pmulhw`: the high 16 bits of the signed 32-bit product.
fn mul_high(a: i16, b: i16) -> i16 {
    ((i32::from(a) * i32::from(b)) >> 16) as i16
}

/// `packuswb`: saturate to a byte.
fn to_u8(x: i16) -> u8 {
    x.clamp(0, 255) as u8
}

/// The `width x height` RGB24 bytes (HWC) of a 4:2:0 frame.
pub fn i420_to_rgb24(planes: &Planes, width: usize, height: usize) -> Vec<u8> {
    let c = Coefficients::limited_bt601();
    let mut out = vec![0u8; width * height * 3];
    for (row, dst) in out.chunks_exact_mut(width * 3).enumerate() {
        let y_row = &planes.y[row * planes.y_stride..][..width];
        let uv = (row / 2) * planes.uv_stride;
        let chroma = planes.u[uv..].iter().zip(&planes.v[uv..]);
        // Two pixels share one chroma sample: its three terms are computed once for both.
        for ((pair, lumas), (&u, &v)) in dst.chunks_mut(6).zip(y_row.chunks(2)).zip(chroma) {
            // psllw 3, then psubsw of the chroma offset (128 << 3).
            let u = (i16::from(u) << 3).saturating_sub(128 << 3);
            let v = (i16::from(v) << 3).saturating_sub(128 << 3);
            let r = mul_high(v, c.v_to_r);
            let g = mul_high(u, c.u_to_g).saturating_add(mul_high(v, c.v_to_g));
            let b = mul_high(u, c.u_to_b);
            for (px, &luma) in pair.chunks_exact_mut(3).zip(lumas) {
                // psllw 3, psubw of the luma offset, pmulhw by the luma coefficient.
                let y = mul_high((i16::from(luma) << 3).wrapping_sub(c.y_offset), c.y);
                px[0] = to_u8(y.saturating_add(r));
                px[1] = to_u8(y.saturating_add(g));
                px[2] = to_u8(y.saturating_add(b));
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Purpose: the constants are swscale's for its default colourspace (worked by hand
    /// from `ff_yuv2rgb_c_init_tables`: cy = 76309, 76309 * 2^13 / 2^16 = 9538.6 -> 9539,
    /// ...), and black, white and the grey axis come out as swscale gives them.
    #[test]
    fn constants_and_the_grey_axis() {
        let c = Coefficients::limited_bt601();
        assert_eq!(
            c,
            Coefficients {
                y: 9539,
                y_offset: 128,
                v_to_r: 13075,
                u_to_b: 16525,
                u_to_g: -3209,
                v_to_g: -6660,
            }
        );
        let grey = |luma: u8| {
            let planes = Planes {
                y: &[luma; 4],
                y_stride: 2,
                u: &[128],
                v: &[128],
                uv_stride: 1,
            };
            i420_to_rgb24(&planes, 2, 2)
        };
        assert_eq!(grey(16), vec![0; 12]);
        assert_eq!(grey(235), vec![255; 12]);
        assert_eq!(grey(234), vec![253; 12]);
        assert_eq!(grey(255), vec![255; 12]);
        // 8 * (126 - 16) * 9539 >> 16 = 128.09 -> 128.
        assert_eq!(grey(126), vec![128; 12]);
    }
}
