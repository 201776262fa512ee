//! The scaling function (paper section 6, model.md section 7): `s-` fades pixels below the
//! threshold `l` to black, `s+` amplifies cone pixels above `l rho` toward white, and between
//! the two the pixel is kept as is (linearity, property 2).
//!
//! - `s-` (Eq. 21, as printed, on linear values): a Planck-taper window, 0 at or below
//!   `t0 = l / alpha0`, 1 at or above `t1 = l`, and in between `1 / (exp(Z) + 1)` with
//!   `Z = (t1 - t0) / (x - t1) + (t1 - t0) / (x - t0)`: C-infinity, all derivatives 0 at both
//!   ends.
//! - `s+` (Eq. 22 as printed is not continuous; model.md's reading): 1 below `t2 = l rho`; for
//!   `u = x / t2 >= 1`, `x s+(x) = t2 (1 + (u - 1 + c)^alpha1 - c^alpha1)` with
//!   `c = (1 / alpha1)^(1 / (alpha1 - 1))`. At `u = 1` the value is `t2` and the slope
//!   `alpha1 c^(alpha1 - 1) = 1`, so `x s+(x)` continues `x` with a continuous derivative, and
//!   it grows like `x^alpha1` (superlinear) above.
//!
//! `s-` and `s+` take the class's luminance (Y for cones, R for rods); the renderer scales the
//! pixel's RGB by the factor, so hue is kept (model.md 7).

use crate::error::PipelineError;

/// The constants of the scaling function. `Default` is the paper's values (model.md 7).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScalingParams {
    /// Visible dynamic range, the same rho as adaptation (1600).
    pub rho: f64,
    /// Minimum-threshold smoothing: `s-` starts at `l / alpha0` (100; the paper's "alpha1 =
    /// 100" is this constant misnamed, see the Figure 6 caption).
    pub alpha0: f64,
    /// Maximum-threshold smoothing: the exponent of `s+` above `l rho` (1.2; the paper's
    /// "alpha2 = 1.2").
    pub alpha1: f64,
}

impl Default for ScalingParams {
    fn default() -> Self {
        ScalingParams {
            rho: 1600.0,
            alpha0: 100.0,
            alpha1: 1.2,
        }
    }
}

impl ScalingParams {
    /// Checks the constants: rho, alpha0 > 1 (so that `t0 < t1 < t2`), alpha1 > 1 (so that `c`
    /// exists and `s+` grows).
    pub fn validate(&self) -> Result<(), PipelineError> {
        for (field, v) in [
            ("rho", self.rho),
            ("alpha0", self.alpha0),
            ("alpha1", self.alpha1),
        ] {
            if !(v.is_finite() && v > 1.0) {
                return Err(PipelineError::value(
                    field,
                    format!("{v}; expected a number > 1"),
                ));
            }
        }
        Ok(())
    }
}

/// The scaling function for one threshold `l` (one class, one frame), its breakpoints
/// precomputed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scaling {
    t0: f64,
    t1: f64,
    t2: f64,
    alpha1: f64,
    c: f64,
    c_pow: f64,
}

impl Scaling {
    /// Checks `params` and the threshold `l` (finite, positive; cd/m^2 or scotopic cd/m^2).
    pub fn new(params: &ScalingParams, l: f64) -> Result<Self, PipelineError> {
        params.validate()?;
        if !(l.is_finite() && l > 0.0) {
            return Err(PipelineError::value(
                "threshold",
                format!("{l}; expected > 0"),
            ));
        }
        let a1 = params.alpha1;
        let c = (1.0 / a1).powf(1.0 / (a1 - 1.0));
        Ok(Scaling {
            t0: l / params.alpha0,
            t1: l,
            t2: l * params.rho,
            alpha1: a1,
            c,
            c_pow: c.powf(a1),
        })
    }

    /// The breakpoints `(t0, t1, t2)`.
    pub fn breakpoints(&self) -> (f64, f64, f64) {
        (self.t0, self.t1, self.t2)
    }

    /// `s-(x)` (Eq. 21): 0 at or below t0 (and for NaN), 1 at or above t1.
    #[inline]
    pub fn minus(&self, x: f64) -> f64 {
        if x.is_nan() || x <= self.t0 {
            return 0.0;
        }
        if x >= self.t1 {
            return 1.0;
        }
        let w = self.t1 - self.t0;
        let z = w / (x - self.t1) + w / (x - self.t0);
        // exp overflows to inf for z > 709: the result is then exactly 0, as it should be.
        1.0 / (z.exp() + 1.0)
    }

    /// `s+(x)`: 1 below t2 (and for NaN), `t2 (1 + (u - 1 + c)^alpha1 - c^alpha1) / x` above.
    #[inline]
    pub fn plus(&self, x: f64) -> f64 {
        if x.is_nan() || x < self.t2 {
            return 1.0;
        }
        let u = x / self.t2;
        (1.0 + (u - 1.0 + self.c).powf(self.alpha1) - self.c_pow) / u
    }

    /// The complete cone scaling `s+(x) s-(x)` (Eq. 24).
    #[inline]
    pub fn both(&self, x: f64) -> f64 {
        self.plus(x) * self.minus(x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fig6() -> Scaling {
        // The Figure 6 caption's parameters: l = 30, rho = 2.3, alpha0 = 100, alpha1 = 1.1.
        Scaling::new(
            &ScalingParams {
                rho: 2.3,
                alpha0: 100.0,
                alpha1: 1.1,
            },
            30.0,
        )
        .unwrap()
    }

    fn paper(l: f64) -> Scaling {
        Scaling::new(&ScalingParams::default(), l).unwrap()
    }

    /// Central difference.
    fn deriv(f: impl Fn(f64) -> f64, x: f64, h: f64) -> f64 {
        (f(x + h) - f(x - h)) / (2.0 * h)
    }

    #[test]
    fn s_minus_ends_and_known_values() {
        for s in [fig6(), paper(1e-3), paper(5.0)] {
            let (t0, t1, _) = s.breakpoints();
            assert_eq!(s.minus(t0), 0.0);
            assert_eq!(s.minus(0.5 * t0), 0.0);
            assert_eq!(s.minus(0.0), 0.0);
            assert_eq!(s.minus(f64::NAN), 0.0);
            assert_eq!(s.minus(t1), 1.0);
            assert_eq!(s.minus(10.0 * t1), 1.0);
            // Midpoint: Z = w / (-w/2) + w / (w/2) = 0, s = 1/2.
            assert!((s.minus(0.5 * (t0 + t1)) - 0.5).abs() < 1e-12);
            // A quarter of the way: Z = -4/3 + 4 = 8/3, s = 1 / (e^(8/3) + 1) = 0.0649692.
            assert!((s.minus(t0 + 0.25 * (t1 - t0)) - 0.0649692).abs() < 1e-7);
        }
    }

    #[test]
    fn s_minus_is_monotonic_and_c1() {
        let s = fig6();
        let (t0, t1, _) = s.breakpoints();
        let mut prev = 0.0;
        let n = 20_000;
        for i in 0..=n {
            let x = t0 * 0.5 + (t1 * 1.5 - t0 * 0.5) * i as f64 / n as f64;
            let v = s.minus(x);
            assert!(v >= prev, "not monotonic at {x}");
            assert!((0.0..=1.0).contains(&v));
            prev = v;
        }
        // The derivative tends to 0 at both ends (the one-sided derivatives outside are 0).
        let h = (t1 - t0) * 1e-6;
        let f = |x: f64| s.minus(x);
        assert!(deriv(f, t0 + 0.002 * (t1 - t0), h).abs() < 1e-6);
        assert!(deriv(f, t1 - 0.002 * (t1 - t0), h).abs() < 1e-6);
        // And it is bounded in between: no kink or jump (largest slope about 4 / (t1 - t0)).
        let max_slope = (1..1000)
            .map(|i| deriv(f, t0 + (t1 - t0) * i as f64 / 1000.0, h).abs())
            .fold(0.0, f64::max);
        assert!(max_slope < 5.0 / (t1 - t0), "{max_slope}");
    }

    #[test]
    fn s_plus_is_one_below_and_c1_at_t2() {
        for s in [fig6(), paper(1e-2), paper(3.0)] {
            let (_, t1, t2) = s.breakpoints();
            assert_eq!(s.plus(t1), 1.0);
            assert_eq!(s.plus(0.999_999 * t2), 1.0);
            assert_eq!(s.plus(t2), 1.0);
            // Continuity: just above t2 the value is 1 to second order.
            let e = 1e-6;
            assert!((s.plus(t2 * (1.0 + e)) - 1.0).abs() < 1e-9);
            // First derivative from the right at t2 matches the 0 from the left.
            let h = t2 * 1e-7;
            let right = (s.plus(t2 + 2.0 * h) - s.plus(t2 + h)) / h;
            assert!(right.abs() * t2 < 1e-5, "slope {right}");
            // Slope of x s+(x) is 1 on both sides.
            let g = |x: f64| x * s.plus(x);
            let r = (g(t2 + 2.0 * h) - g(t2 + h)) / h;
            let l = (g(t2 - h) - g(t2 - 2.0 * h)) / h;
            assert!((r - 1.0).abs() < 1e-5 && (l - 1.0).abs() < 1e-6, "{l} {r}");
        }
    }

    #[test]
    fn s_plus_known_values_and_superlinear() {
        // alpha1 = 1.2: c = (1/1.2)^5 = 0.4018776, c^1.2 = 0.3348980.
        // u = 2: 1 + 1.4018776^1.2 - 0.3348980 = 2.1649668, s+ = 1.0824834.
        // u = 10: 1 + 9.4018776^1.2 - 0.3348980 = 15.3833973, s+ = 1.5383397.
        let s = paper(0.5);
        let (_, _, t2) = s.breakpoints();
        assert!((s.plus(2.0 * t2) - 1.0824834).abs() < 1e-6);
        assert!((s.plus(10.0 * t2) - 1.5383397).abs() < 1e-6);
        // Superlinear: x s+(x) has an increasing slope above t2, and s+ increases.
        let g = |x: f64| x * s.plus(x);
        let mut prev_slope = 1.0;
        let mut prev = 1.0;
        for i in 1..200 {
            let x = t2 * (1.0 + 0.1 * i as f64);
            let slope = deriv(g, x, t2 * 1e-5);
            assert!(slope > prev_slope, "slope not increasing at {x}");
            assert!(s.plus(x) > prev);
            prev_slope = slope;
            prev = s.plus(x);
        }
        assert_eq!(s.plus(f64::NAN), 1.0);
        // The product (Eq. 24) is s- below, 1 in the window, s+ above.
        assert_eq!(s.both(0.3), s.minus(0.3));
        assert_eq!(s.both(10.0), 1.0);
        assert_eq!(s.both(4.0 * t2), s.plus(4.0 * t2));
    }

    #[test]
    fn bad_parameters_are_errors() {
        let p = ScalingParams::default();
        assert!(Scaling::new(&p, 0.0).is_err());
        assert!(Scaling::new(&p, f64::INFINITY).is_err());
        assert!(Scaling::new(&ScalingParams { alpha1: 1.0, ..p }, 1.0).is_err());
        assert!(Scaling::new(&ScalingParams { alpha0: 0.5, ..p }, 1.0).is_err());
        assert!(Scaling::new(&ScalingParams { rho: f64::NAN, ..p }, 1.0).is_err());
    }
}
