//! Fast f32 approximations of `log2`, `exp2` and friends for the per-pixel render passes,
//! where the standard library's correctly rounded functions (tens of cycles each) would take
//! most of the frame budget. Branch-free, so loops over them auto-vectorise; every function
//! is tested against `std` for its documented error bound.
//!
//! Accuracy is far beyond what an 8-bit display can show: an 8-bit code is a 0.4% step, the
//! approximations below are better than 2e-5 relative.

/// `log2(2) = 1` over `ln(2)`, i.e. `1 / ln 2`: converts natural-log series to base 2.
const INV_LN2: f32 = std::f32::consts::LOG2_E;
/// `log10(2)`: converts base-2 logarithms to base 10.
const LOG10_2: f32 = std::f32::consts::LOG10_2;
/// `log2(10)`: converts base-10 exponents to base 2.
const LOG2_10: f32 = std::f32::consts::LOG2_10;

/// `log2(x)` for positive normal `x`, absolute error below 2e-5. Zero, negative, NaN and
/// subnormal inputs give garbage (callers mask them first).
#[inline(always)]
pub fn log2(x: f32) -> f32 {
    let bits = x.to_bits();
    // Exponent and mantissa: x = m * 2^e with m in [1, 2).
    let e = (((bits >> 23) & 0xff) as i32).wrapping_sub(127);
    let m = f32::from_bits((bits & 0x007f_ffff) | 0x3f80_0000);
    // Fold m into [0.75, 1.5) so the series variable stays below 0.2 in magnitude.
    let big = m > 1.5;
    let m = if big { 0.5 * m } else { m };
    let e = if big { e.wrapping_add(1) } else { e };
    // ln m = 2 atanh(t), t = (m - 1) / (m + 1) in [-1/7, 1/5): series to t^7, error below
    // 2 (1/5)^9 / 9 / (1 - 1/25) = 1.2e-7 (natural log), i.e. under 2e-7 in log2.
    let t = (m - 1.0) / (m + 1.0);
    let t2 = t * t;
    let series = t * (2.0 + t2 * (2.0 / 3.0 + t2 * (2.0 / 5.0 + t2 * (2.0 / 7.0))));
    e as f32 + series * INV_LN2
}

/// `log10(x)` for positive normal `x` (see [`log2`]).
#[inline(always)]
pub fn log10(x: f32) -> f32 {
    log2(x) * LOG10_2
}

/// `2^x`, relative error below 2e-6 for `x` in [-126, 127]; inputs outside are clamped to that
/// range (so very negative inputs give about 1e-38, not 0; callers that need 0 test first).
/// NaN counts as -126.
///
/// Vector-friendly: the integer part is found by the "magic number" rounding (adding 1.5 x 2^23
/// puts the rounded integer in the low mantissa bits), so there is no float-to-int conversion
/// (whose saturating semantics cost a fix-up per lane) and no branch.
#[inline(always)]
pub fn exp2(x: f32) -> f32 {
    // Selects, not clamp: clamp's NaN checks would add a branch to a vectorised loop; these
    // compile to one max and one min per vector (NaN takes the lower bound).
    let x = if x > -126.0 { x } else { -126.0 };
    let x = if x < 127.0 { x } else { 127.0 };
    let big = x + ROUND_MAGIC;
    let n = big - ROUND_MAGIC;
    // f in [-0.5, 0.5].
    let f = x - n;
    // 2^f = e^(f ln 2), |f ln 2| <= 0.347: Taylor series to degree 6, truncation error
    // 0.347^7 / 7! = 1.2e-7 relative.
    let y = f * std::f32::consts::LN_2;
    // Coefficients as constants (1/k!): a division by a literal is not folded into a multiply.
    const C: [f32; 7] = [
        1.0,
        1.0,
        0.5,
        1.0 / 6.0,
        1.0 / 24.0,
        1.0 / 120.0,
        1.0 / 720.0,
    ];
    let p = C[0] + y * (C[1] + y * (C[2] + y * (C[3] + y * (C[4] + y * (C[5] + y * C[6])))));
    // The integer n sits in the low bits of `big`: n + 127 is the biased exponent (1..=254).
    let e = (big.to_bits() as i32)
        .wrapping_sub(ROUND_MAGIC_BITS)
        .wrapping_add(127);
    p * f32::from_bits((e as u32) << 23)
}

/// 1.5 x 2^23: adding it to a float of magnitude below 2^22 rounds it to an integer (ties to
/// even, the default rounding mode) held in the low mantissa bits.
pub const ROUND_MAGIC: f32 = 12_582_912.0;
/// The bit pattern of [`ROUND_MAGIC`] (an integer `n` added gives these bits plus `n`).
pub const ROUND_MAGIC_BITS: i32 = 0x4B40_0000;

/// `round(x)` to the nearest integer, ties to even, as an integer, for `0 <= x < 2^22` (the
/// caller guarantees the range; NaN is not allowed). No float-to-int conversion instruction.
#[inline(always)]
pub fn round_small(x: f32) -> u32 {
    ((x + ROUND_MAGIC).to_bits() as i32).wrapping_sub(ROUND_MAGIC_BITS) as u32
}

/// `1 / sqrt(x)` for positive normal `x`, relative error below 5e-6 (a bit-level first
/// guess, error up to 3.4e-2, and two Newton steps: 1.8e-3, then 4.7e-6). The Purkinje gain
/// control (Eq. 27) needs no more: 5e-6 of the rod term is 1e-3 of an 8-bit code.
#[inline(always)]
pub fn rsqrt(x: f32) -> f32 {
    // The classic first guess: halving the exponent by a shift of the bit pattern.
    let y = f32::from_bits(0x5f37_59df_u32.wrapping_sub(x.to_bits() >> 1));
    let h = 0.5 * x;
    let y = y * (1.5 - h * y * y);
    y * (1.5 - h * y * y)
}

/// `10^x` (see [`exp2`]; `x` is clamped to about [-37.9, 38.2]).
#[inline(always)]
pub fn exp10(x: f32) -> f32 {
    exp2(x * LOG2_10)
}

/// `e^x` (see [`exp2`]).
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    exp2(x * INV_LN2)
}

/// `x^p` for positive normal `x` (see [`log2`], [`exp2`]).
#[inline(always)]
pub fn powf(x: f32, p: f32) -> f32 {
    exp2(p * log2(x))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Log-spaced test points over the whole normal f32 range and a dense sweep of one octave.
    fn points() -> impl Iterator<Item = f32> {
        let sweep = (0..20_000).map(|i| 1.0 + i as f32 / 10_000.0);
        let wide = (-3700..3800).map(|i| 10f32.powf(i as f32 / 100.0));
        sweep.chain(wide).filter(|x| x.is_normal())
    }

    #[test]
    fn log2_and_log10_are_within_their_bound() {
        let mut worst = 0.0f64;
        for x in points() {
            let want = f64::from(x).log2();
            let err = (f64::from(log2(x)) - want).abs();
            worst = worst.max(err);
            let err10 = (f64::from(log10(x)) - f64::from(x).log10()).abs();
            assert!(err10 < 1e-5, "log10({x}) off by {err10}");
        }
        assert!(worst < 2e-5, "log2 worst error {worst}");
        // Exact at powers of two.
        for e in -120..120 {
            assert_eq!(log2(2f32.powi(e)), e as f32);
        }
    }

    #[test]
    fn exp2_exp10_exp_and_powf_are_within_their_bound() {
        let mut worst = 0.0f64;
        for i in -125_000..126_000 {
            let x = i as f32 / 1000.0;
            let want = f64::from(x).exp2();
            let rel = (f64::from(exp2(x)) / want - 1.0).abs();
            worst = worst.max(rel);
        }
        assert!(worst < 2e-6, "exp2 worst relative error {worst}");
        for i in -300..300 {
            let x = i as f32 / 10.0;
            let rel = (f64::from(exp10(x)) / 10f64.powf(f64::from(x)) - 1.0).abs();
            assert!(rel < 2e-5, "exp10({x}): {rel}");
            let rel = (f64::from(exp(x)) / f64::from(x).exp() - 1.0).abs();
            assert!(rel < 1e-5, "exp({x}): {rel}");
        }
        for (x, p) in [(2.0f32, 1.2f32), (0.37, -0.5), (1e-4, 0.25), (9.4, 1.2)] {
            let rel = (f64::from(powf(x, p)) / f64::from(x).powf(f64::from(p)) - 1.0).abs();
            assert!(rel < 1e-5, "{x}^{p}: {rel}");
        }
        // rsqrt and round_small.
        let mut worst = 0.0f64;
        for x in points() {
            let want = 1.0 / f64::from(x).sqrt();
            worst = worst.max((f64::from(rsqrt(x)) / want - 1.0).abs());
        }
        assert!(worst < 5e-6, "rsqrt worst relative error {worst}");
        for (x, want) in [
            (0.0f32, 0u32),
            (0.49, 0),
            (0.5, 0),
            (1.5, 2),
            (2.5, 2),
            (16383.6, 16384),
        ] {
            assert_eq!(round_small(x), want, "{x}");
        }
        // Clamped ends stay finite.
        assert!(exp2(-1000.0) > 0.0 && exp2(-1000.0) < 1e-37);
        assert!(exp2(1000.0).is_finite());
    }
}
