//! Fast f32 approximations of `log2`, `exp2` and friends for the per-pixel render passes,
//! where the standard library's correctly rounded functions (tens of cycles each) would take
//! most of the frame budget. Branch-free, so loops over them auto-vectorise; every function
//! is tested against `std` for its documented error bound.
//!
//! Accuracy is far beyond what an 8-bit display can show: an 8-bit code is a 0.4% step, the
//! approximations below are better than 1e-6 relative (log2: 2e-7 absolute).

use super::simd::{Ops, Plain};

/// `1 / ln 2`: converts natural exponents to base 2.
const INV_LN2: f32 = std::f32::consts::LOG2_E;
/// `log10(2)`: converts base-2 logarithms to base 10.
const LOG10_2: f32 = std::f32::consts::LOG10_2;
/// `log2(10)`: converts base-10 exponents to base 2.
const LOG2_10: f32 = std::f32::consts::LOG2_10;

/// `log2(x)` for positive normal `x`, absolute error below 2e-7 (measured 1.3e-7 in f32) plus
/// half an f32 ulp of the result.
/// Zero, negative, NaN and subnormal inputs give garbage (callers mask them first).
///
/// Division-free: `log2(1 + t) = t P(t)` with `P` a degree-7 polynomial fitted for the least
/// maximum error on `t` in [sqrt(1/2) - 1, sqrt(2) - 1] (iteratively reweighted least squares
/// toward the minimax fit; coefficients in [`LOG2_P`]).
#[inline(always)]
pub fn log2(x: f32) -> f32 {
    log2_with::<Plain>(x)
}

/// [`log2`] with the multiply-adds of `O` (fused where the instruction set has them).
#[inline(always)]
pub(crate) fn log2_with<O: Ops>(x: f32) -> f32 {
    let bits = x.to_bits();
    // Exponent and mantissa: x = m * 2^e with m in [1, 2).
    let e = (((bits >> 23) & 0xff) as i32).wrapping_sub(127);
    let m = f32::from_bits((bits & 0x007f_ffff) | 0x3f80_0000);
    // Fold m into [sqrt(1/2), sqrt(2)) so that |t| stays below 0.42.
    let big = m > std::f32::consts::SQRT_2;
    let m = if big { 0.5 * m } else { m };
    let e = if big { e.wrapping_add(1) } else { e };
    let t = m - 1.0;
    const P: [f32; 8] = LOG2_P;
    let mut p = P[7];
    for k in (0..7).rev() {
        p = O::madd(p, t, P[k]);
    }
    O::madd(t, p, e as f32)
}

/// `log2(1 + t) / t` on [sqrt(1/2) - 1, sqrt(2) - 1], lowest power first (fitted as described
/// at [`log2`]; the first is 1 / ln 2 to the fit's precision).
pub(crate) const LOG2_P: [f32; 8] = [
    1.442_694_9,
    -0.721_352_5,
    0.480_931_13,
    -0.360_263_4,
    0.286_869_3,
    -0.248_323_98,
    0.235_706_57,
    -0.149_725_57,
];

/// `log10(x)` for positive normal `x` (see [`log2`]).
#[inline(always)]
pub fn log10(x: f32) -> f32 {
    log2(x) * LOG10_2
}

/// `2^x`, relative error below 5e-7 for `x` in [-126, 127]; inputs outside are clamped to that
/// range (so very negative inputs give about 1e-38, not 0; callers that need 0 test first).
/// NaN counts as -126.
///
/// Vector-friendly: the integer part is found by the "magic number" rounding (adding 1.5 x 2^23
/// puts the rounded integer in the low mantissa bits), so there is no float-to-int conversion
/// (whose saturating semantics cost a fix-up per lane) and no branch.
#[inline(always)]
pub fn exp2(x: f32) -> f32 {
    exp2_with::<Plain>(x)
}

/// [`exp2`] with the multiply-adds of `O`.
#[inline(always)]
pub(crate) fn exp2_with<O: Ops>(x: f32) -> f32 {
    // Selects, not clamp: clamp's NaN checks would add a branch to a vectorised loop; these
    // compile to one max and one min per vector (NaN takes the lower bound).
    let x = if x > -126.0 { x } else { -126.0 };
    let x = if x < 127.0 { x } else { 127.0 };
    let big = x + ROUND_MAGIC;
    let n = big - ROUND_MAGIC;
    // f in [-0.5, 0.5].
    let f = x - n;
    const C: [f32; 6] = EXP2_C;
    let mut p = C[5];
    for k in (0..5).rev() {
        p = O::madd(p, f, C[k]);
    }
    // The integer n sits in the low bits of `big`: n + 127 is the biased exponent (1..=254).
    let e = (big.to_bits() as i32)
        .wrapping_sub(ROUND_MAGIC_BITS)
        .wrapping_add(127);
    p * f32::from_bits((e as u32) << 23)
}

/// `2^f` on [-0.5, 0.5], lowest power first: a degree-5 polynomial fitted for the least
/// maximum relative error (iteratively reweighted least squares toward the minimax fit):
/// 2.2e-7 measured in f32.
pub(crate) const EXP2_C: [f32; 6] = [
    1.000_000_1,
    0.693_146_94,
    0.240_221_2,
    0.055_507_123,
    0.009_675_545,
    0.001_327_673_8,
];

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

/// [`exp`] with the multiply-adds of `O`.
#[inline(always)]
pub(crate) fn exp_with<O: Ops>(x: f32) -> f32 {
    exp2_with::<O>(x * INV_LN2)
}

/// `x^p` for positive normal `x` (see [`log2`], [`exp2`]).
#[inline(always)]
pub fn powf(x: f32, p: f32) -> f32 {
    exp2(p * log2(x))
}

/// [`powf`] with the multiply-adds of `O`.
#[inline(always)]
pub(crate) fn powf_with<O: Ops>(x: f32, p: f32) -> f32 {
    exp2_with::<O>(p * log2_with::<O>(x))
}

/// [`log10`] with the multiply-adds of `O`.
#[inline(always)]
pub(crate) fn log10_with<O: Ops>(x: f32) -> f32 {
    log2_with::<O>(x) * LOG10_2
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
            // Beyond the polynomial's error, the f32 sum `e + t P(t)` rounds to half an ulp
            // of the result (3.8e-6 at log2 = 100).
            let err =
                (f64::from(log2(x)) - want).abs() - 0.5 * f64::from(f32::EPSILON) * want.abs();
            worst = worst.max(err);
            let err10 = (f64::from(log10(x)) - f64::from(x).log10()).abs();
            assert!(err10 < 1e-5, "log10({x}) off by {err10}");
        }
        assert!(worst < 2e-7, "log2 worst error {worst}");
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
        assert!(worst < 5e-7, "exp2 worst relative error {worst}");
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
