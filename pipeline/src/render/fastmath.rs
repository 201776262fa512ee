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
    let e = ((bits >> 23) & 0xff) as i32 - 127;
    let m = f32::from_bits((bits & 0x007f_ffff) | 0x3f80_0000);
    // Fold m into [0.75, 1.5) so the series variable stays below 0.2 in magnitude.
    let big = m > 1.5;
    let m = if big { 0.5 * m } else { m };
    let e = if big { e + 1 } else { e };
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
/// NaN gives garbage.
#[inline(always)]
pub fn exp2(x: f32) -> f32 {
    // max/min, not clamp: clamp's NaN checks would add a branch to a vectorised loop.
    #[allow(clippy::manual_clamp)]
    let x = x.max(-126.0).min(127.0);
    // floor without a libm call (baseline x86_64 has no round instruction): truncate, then
    // step down for negative non-integers.
    let t = x as i32 as f32;
    let n = if t > x { t - 1.0 } else { t };
    let f = x - n;
    // 2^f = e^(f ln 2) for f in [0, 1): Horner series to degree 7, truncation error
    // (ln 2)^8 / 8! = 1.3e-6 relative at f -> 1.
    let y = f * std::f32::consts::LN_2;
    // Coefficients as constants (1/k!): a division by a literal is not folded into a multiply.
    const C: [f32; 8] = [
        1.0,
        1.0,
        0.5,
        1.0 / 6.0,
        1.0 / 24.0,
        1.0 / 120.0,
        1.0 / 720.0,
        1.0 / 5040.0,
    ];
    let p = C[0]
        + y * (C[1] + y * (C[2] + y * (C[3] + y * (C[4] + y * (C[5] + y * (C[6] + y * C[7]))))));
    let scale = f32::from_bits(((n as i32 + 127) as u32) << 23);
    p * scale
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
        // Clamped ends stay finite.
        assert!(exp2(-1000.0) > 0.0 && exp2(-1000.0) < 1e-37);
        assert!(exp2(1000.0).is_finite());
    }
}
