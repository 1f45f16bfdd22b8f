//! `exp`, `erf` and `tanh` in f32 written so that a loop over a slice of them compiles to
//! vector instructions (AVX2 / AVX-512 with the workspace's `target-cpu=native`).
//!
//! Why by hand: `f32::exp` / `tanh` and `libm::erff` are scalar library calls that a loop
//! cannot vectorise. In perf of the `small` preset's policy step they and candle's
//! activations (which call them) took 14 % of the step, where PyTorch runs vectorised
//! versions (Sleef). Written in plain f32 arithmetic, the compiler vectorises the loops
//! that call them, with no SIMD types in the model code. Each is a textbook
//! approximation without branches: `exp` within 4 units in the last place of the f64
//! value, `erf` and `tanh` within 2e-7 of it (tests below, over dense grids).

/// `e^x`: Cephes' `expf`, range reduction by `ln 2` in two parts and a degree-7 polynomial;
/// 0 below -87.3 and +inf above 88.7 (as `f32::exp`, except that it flushes subnormals).
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    const HI: f32 = 88.722_84;
    const LO: f32 = -87.336_54;
    let xc = x.clamp(LO, HI);
    let n = (xc * std::f32::consts::LOG2_E + 0.5).floor();
    let r = xc - n * 0.693_359_4 + n * 2.121_944_4e-4;
    let p = 1.987_569_1e-4_f32;
    let p = p.mul_add(r, 1.398_2e-3);
    let p = p.mul_add(r, 8.333_452e-3);
    let p = p.mul_add(r, 4.166_579_6e-2);
    let p = p.mul_add(r, 1.666_666_5e-1);
    let p = p.mul_add(r, 0.5);
    let y = (p * r).mul_add(r, r) + 1.0;
    // 2^n by the exponent bits, in two halves so that n = 128 (x near 88.7) stays finite.
    // The integer m (|m| <= 64) is read from the low mantissa bits of m + 1.5 * 2^23, not
    // by `m as i32`: Rust's saturating float-to-int cast does not vectorise (that scalar
    // cast makes SiLU 3-4x slower; docs/research-log.md, "`exp` did not vectorise").
    let half = (n * 0.5).floor();
    let pow2 = |m: f32| {
        let biased = (m + 12_582_912.0).to_bits().wrapping_sub(0x4B40_0000 - 127);
        f32::from_bits(biased << 23)
    };
    let y = y * pow2(half) * pow2(n - half);
    // Selects, not branches, so that a loop of them stays vectorised.
    if x.is_nan() {
        x
    } else if x > HI {
        f32::INFINITY
    } else if x < LO {
        0.0
    } else {
        y
    }
}

/// `erf(x)`: the odd rational approximation `x P(x^2) / Q(x^2)` on x clamped to [-4, 4]
/// that Eigen uses for `erf` (absolute error 6.5e-8 in exact arithmetic; at |x| = 4, erf
/// is 1 to f32 precision), evaluated in f64: in f32 its rounding reaches 4.4e-7.
#[inline(always)]
pub fn erf(x: f32) -> f32 {
    let x = f64::from(x.clamp(-4.0, 4.0));
    let x2 = x * x;
    let p = [
        2.770_681_424_959_02e-8,
        -2.101_024_020_825_08e-6,
        -5.692_506_394_623_46e-5,
        -7.349_906_303_268_55e-4,
        -2.954_599_808_540_25e-3,
        -1.609_603_332_624_15e-2,
    ]
    .iter()
    .fold(-2.726_142_258_013_06e-10_f64, |p, &c| p.mul_add(x2, c));
    let q = [
        -2.133_740_552_789_05e-4,
        -1.682_826_974_382_03e-3,
        -7.373_329_167_204_68e-3,
        -1.426_473_905_141_89e-2,
    ]
    .iter()
    .fold(-1.456_607_184_649_96e-5_f64, |q, &c| q.mul_add(x2, c));
    (x * p / q) as f32
}

/// `tanh(x)` as `1 - 2 / (e^(2|x|) + 1)` with the sign of `x` (absolute error near one
/// unit of 1.0, which is what GELU's `1 + tanh` keeps); below |x| = 0.0625 its Taylor
/// series to x^7, where that form would lose relative precision near 0.
#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    let a = x.abs();
    let big = 1.0 - 2.0 / (exp(2.0 * a) + 1.0);
    let a2 = a * a;
    let small = (a2.mul_add(
        a2.mul_add(a2.mul_add(-17.0 / 315.0, 2.0 / 15.0), -1.0 / 3.0),
        1.0,
    )) * a;
    let y = if a < 0.0625 { small } else { big };
    y.copysign(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Largest difference from `reference` over `xs`, relative to max(|reference|, `floor`).
    fn worst(f: fn(f32) -> f32, reference: fn(f64) -> f64, xs: &[f32], floor: f64) -> f64 {
        xs.iter()
            .map(|&x| {
                let want = reference(f64::from(x));
                (f64::from(f(x)) - want).abs() / want.abs().max(floor)
            })
            .fold(0.0, f64::max)
    }

    fn grid(lo: f32, hi: f32, n: usize) -> Vec<f32> {
        (0..=n)
            .map(|i| lo + (hi - lo) * i as f32 / n as f32)
            .collect()
    }

    #[test]
    fn exp_is_within_a_few_ulp_of_f64() {
        let xs = grid(-87.0, 88.5, 400_000);
        let rel = worst(exp, f64::exp, &xs, 0.0);
        assert!(
            rel < 4.0 * f64::from(f32::EPSILON),
            "exp: relative error {rel:e}"
        );
        assert_eq!(exp(0.0), 1.0);
        assert_eq!(exp(100.0), f32::INFINITY);
        assert_eq!(exp(-100.0), 0.0);
        assert_eq!(exp(f32::NEG_INFINITY), 0.0);
        assert!(exp(f32::NAN).is_nan());
    }

    #[test]
    fn erf_is_within_its_bound() {
        let xs = grid(-6.0, 6.0, 400_000);
        let abs = worst(erf, libm::erf, &xs, 1.0);
        assert!(abs < 1.5e-7, "erf: absolute error {abs:e}");
        assert_eq!(erf(0.0), 0.0);
        assert_eq!(erf(10.0), 1.0);
        assert_eq!(erf(-10.0), -1.0);
    }

    #[test]
    fn tanh_is_within_a_few_ulp_of_f64() {
        let xs = grid(-12.0, 12.0, 400_000);
        let abs = worst(tanh, f64::tanh, &xs, 1.0);
        assert!(abs < 2.0e-7, "tanh: absolute error {abs:e}");
        let rel = worst(tanh, f64::tanh, &grid(-0.5, 0.5, 100_000), 0.0);
        assert!(
            rel < 16.0 * f64::from(f32::EPSILON),
            "tanh: relative error {rel:e}"
        );
        assert_eq!(tanh(0.0), 0.0);
        assert_eq!(tanh(30.0), 1.0);
        assert_eq!(tanh(-30.0), -1.0);
    }
}
