//! Algorithm 1 (paper section 6.1) and the video rule (section 6.2, Eq. 25-26) per pixel, in
//! f32, with the model crate's f64 functions as the references. [`Kernel`] is in turn the
//! per-pixel reference (`Isa::Scalar`) of the vector block kernels in [`super::kernel`].
//!
//! For one pixel `[L, M, S, R]` with photopic luminance `Y`, one rendering at thresholds `l`:
//!
//! ```text
//! hdr(l)    = wb(c_cones) s-(Y, l_cones) + c_rods(l) s-(R, l_rods)
//! b(l, tm)  = tm(hdr(l)) s+(Y, l_cones)
//! ```
//!
//! with `c_cones`, `c_rods` as in [`super::display`]. `c_rods` (the Purkinje shift) is the
//! same in both renderings of a frame: they share one pupil, the goal's (docs/model.md,
//! "Pupil"), so [`Kernel`] holds one [`PurkinjeF32`] and a pixel computes the shift once.
//! Video (model.md section 9): with `l(t)` the viewer's state and `l(inf)` the goal,
//!
//! ```text
//! kappa = Y(b(l(t), id)) / Y(b(l(inf), id))      (0 where the denominator is <= 0)
//! f_t   = kappa b(l(inf), tm) = tm(hdr(l(inf))) * post,  post = kappa s+(Y, l_cones(inf))
//! ```
//!
//! so the fully adapted rendering sets the hue and kappa the brightness. Every tone mapper
//! here maps luminance and scales the RGB vector (`tm(hdr) = gain * hdr`), so `Y(b(l, id)) =
//! Y(hdr(l)) s+` and the identity renderings need only luminances: a pixel costs one RGB
//! rendering and one extra luminance. When `l(t) = l(inf)` the second is skipped (kappa = 1).
//!
//! Modes: `Full` (both classes), `Photopic` (cones only), `Scotopic` (rods only, and no `s+`,
//! which Algorithm 1 defines on the cone luminance).

use std::str::FromStr;

use crate::error::PipelineError;
use crate::model::purkinje::{PurkinjeParams, RodSaturation};
use crate::model::scaling::{Scaling, ScalingParams};

use super::display::PixelMatrix;
use super::fastmath;

/// Which receptor classes a rendering uses (the comparisons the paper shows).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Mode {
    /// Cones and rods: the model.
    #[default]
    Full,
    /// Cones only.
    Photopic,
    /// Rods only.
    Scotopic,
}

impl Mode {
    /// The command-line name.
    pub fn name(self) -> &'static str {
        match self {
            Mode::Full => "full",
            Mode::Photopic => "photopic",
            Mode::Scotopic => "scotopic",
        }
    }
}

impl FromStr for Mode {
    type Err = String;
    fn from_str(s: &str) -> Result<Mode, String> {
        match s {
            "full" => Ok(Mode::Full),
            "photopic" => Ok(Mode::Photopic),
            "scotopic" => Ok(Mode::Scotopic),
            other => Err(format!(
                "unknown mode {other:?}; expected full, photopic or scotopic"
            )),
        }
    }
}

/// `s-` and `s+` for one threshold in f32 (model.md section 7; reference:
/// [`crate::model::Scaling`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScaleF32 {
    pub(crate) t0: f32,
    pub(crate) t1: f32,
    pub(crate) w: f32,
    pub(crate) inv_t2: f32,
    pub(crate) t2: f32,
    pub(crate) alpha1: f32,
    pub(crate) c: f32,
    pub(crate) c_pow: f32,
}

impl ScaleF32 {
    /// Checks `params` and `l` exactly as [`Scaling::new`] does.
    pub fn new(params: &ScalingParams, l: f64) -> Result<ScaleF32, PipelineError> {
        let s = Scaling::new(params, l)?;
        let (t0, t1, t2) = s.breakpoints();
        let a1 = params.alpha1;
        let c = (1.0 / a1).powf(1.0 / (a1 - 1.0));
        Ok(ScaleF32 {
            t0: t0 as f32,
            t1: t1 as f32,
            w: (t1 - t0) as f32,
            inv_t2: (1.0 / t2) as f32,
            t2: t2 as f32,
            alpha1: a1 as f32,
            c: c as f32,
            c_pow: c.powf(a1) as f32,
        })
    }

    /// `s-(x)`: 0 at or below t0 (and NaN), 1 at or above t1, the Planck taper between.
    #[inline(always)]
    pub fn minus(&self, x: f32) -> f32 {
        // Branch-free (the pixel loops vectorise): the taper is computed on x held inside
        // (t0, t1), then selected. exp2 clamps its argument, so a huge z gives about 1e-38
        // instead of overflowing.
        let xc = x.max(self.t0 + 0.25 * self.w).min(self.t1 - 0.25 * self.w);
        let xi = if x > self.t0 && x < self.t1 { x } else { xc };
        let z = self.w / (xi - self.t1) + self.w / (xi - self.t0);
        // Above z = 40 the taper is below 4e-18: take it as 0, so no subnormal (very slow on
        // most CPUs) ever reaches the products downstream.
        let taper = 1.0 / (fastmath::exp(z.min(40.0)) + 1.0);
        let v = if x > self.t0 && z < 40.0 { taper } else { 0.0 };
        if x >= self.t1 {
            1.0
        } else {
            v
        }
    }

    /// `s+(x)`: 1 below t2 (and NaN), `(1 + (u - 1 + c)^alpha1 - c^alpha1) / u` above,
    /// `u = x / t2`.
    #[inline(always)]
    pub fn plus(&self, x: f32) -> f32 {
        // Branch-free: computed at max(x, t2) (1 there), then selected.
        let u = x.max(self.t2) * self.inv_t2;
        let v = (1.0 + fastmath::powf(u - 1.0 + self.c, self.alpha1) - self.c_pow) / u;
        if x >= self.t2 {
            v
        } else {
            1.0
        }
    }
}

/// The Purkinje shift (Appendix 1, Eq. 27-32) for one pupil in f32, with the square root of
/// the default exponent -0.5 taken directly. Reference: [`crate::model::Purkinje::shift`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PurkinjeF32 {
    pub(crate) area: f32,
    pub(crate) gain: f32,
    pub(crate) exponent: f32,
    pub(crate) sqrt_path: bool,
    pub(crate) kappa: [f32; 3],
    pub(crate) inv_m: [f32; 3],
    pub(crate) xk1: f32,
    pub(crate) y: f32,
    pub(crate) z: f32,
    pub(crate) rho: [f32; 4],
    pub(crate) alpha: f32,
    pub(crate) k1: f32,
    pub(crate) half_saturation: Option<f32>,
}

impl PurkinjeF32 {
    /// Checks `params` and the pupil area (mm^2) as [`crate::model::Purkinje::new`] does.
    pub fn new(params: &PurkinjeParams, area_mm2: f64) -> Result<PurkinjeF32, PipelineError> {
        crate::model::Purkinje::new(*params, area_mm2)?;
        Ok(PurkinjeF32 {
            area: area_mm2 as f32,
            gain: params.gain as f32,
            exponent: params.gain_exponent as f32,
            sqrt_path: params.gain_exponent == -0.5,
            kappa: params.kappa.map(|v| v as f32),
            inv_m: params.m.map(|v| (1.0 / v) as f32),
            xk1: (params.x * params.k1) as f32,
            y: params.y as f32,
            z: params.z as f32,
            rho: params.rho.map(|v| v as f32),
            alpha: params.alpha as f32,
            k1: params.k1 as f32,
            half_saturation: match params.rod_saturation {
                RodSaturation::None => None,
                RodSaturation::UnbleachedFraction { half_saturation } => {
                    Some(half_saturation as f32)
                }
            },
        })
    }

    /// The rod-induced `[dL, dM, dS]` in cd/m^2 of one pixel (negative and NaN inputs count
    /// as 0; zero rods give exactly zero).
    #[inline(always)]
    pub fn shift(&self, lmsr: [f32; 4]) -> [f32; 3] {
        let [l, m, s, r] = [
            lmsr[0].max(0.0),
            lmsr[1].max(0.0),
            lmsr[2].max(0.0),
            lmsr[3].max(0.0),
        ];
        let fsat = match self.half_saturation {
            Some(h) => h / (h + r),
            None => 1.0,
        };
        // (The match is per frame, not per pixel: the loops are unswitched on it.)
        // q_rod / A: the shift is linear in q_rod and divided by A at the end, so r * fsat
        // is all that is needed besides q_rod inside the gain control.
        let r_eff = r * fsat;
        let q_rod = r_eff * self.area;
        let q = [l * self.area, m * self.area, s * self.area];
        // Written out (no `array::from_fn`): this runs per pixel and must inline.
        let gc = |i: usize| {
            let base = 1.0 + self.gain * (q[i] + self.kappa[i] * q_rod);
            let p = if self.sqrt_path {
                1.0 / base.sqrt()
            } else {
                fastmath::powf(base, self.exponent)
            };
            p * self.inv_m[i]
        };
        let g = [gc(0), gc(1), gc(2)];
        let lum = self.alpha * g[0] + (1.0 - self.alpha) * g[1];
        let o1 = self.xk1 * (self.rho[0] * g[1] - self.rho[1] * g[0]);
        let o2 = self.y * (self.rho[2] * g[2] - self.k1 * self.rho[3] * lum);
        let o3 = self.z * lum;
        [
            0.5 * (o3 - o1) * r_eff,
            0.5 * (o1 + o3) * r_eff,
            (o2 + o3) * r_eff,
        ]
    }
}

/// One rendering's thresholds as the pixel kernel uses them (its `s-` and `s+` of cones and
/// rods; the Purkinje shift is the frame's, [`Kernel::purkinje`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rendering {
    pub cones: ScaleF32,
    pub rods: ScaleF32,
}

/// Everything the per-pixel kernel needs for one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Kernel {
    /// LMS -> RGB of the white-balanced cones.
    pub cones: PixelMatrix,
    /// Purkinje shift -> RGB (reference gains).
    pub rods: PixelMatrix,
    /// The Purkinje shift of both renderings: one pupil, the goal's (docs/model.md, "Pupil").
    pub purkinje: PurkinjeF32,
    /// The fully adapted rendering `l(inf)`.
    pub goal: Rendering,
    /// The current rendering `l(t)`; `None` when it equals the goal (kappa = 1).
    pub now: Option<Rendering>,
    pub mode: Mode,
}

/// What the kernel gives for one pixel.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PixelOut {
    /// `hdr(l(inf))`, display-white RGB.
    pub hdr: [f32; 3],
    /// `Y(hdr(l(inf)))`: the tone mapper's input.
    pub lum: f32,
    /// `kappa s+(Y, l_cones(inf))`: the factor on the tone-mapped RGB.
    pub post: f32,
    /// `kappa` (for reports and tests).
    pub kappa: f32,
}

impl Kernel {
    /// The rod term of a pixel, shared by both renderings: `(c_rods, Y(c_rods))`, before
    /// each rendering's `s-` of R.
    #[inline(always)]
    fn rod_term(&self, lmsr: [f32; 4]) -> ([f32; 3], f32) {
        // Branch-free: the shift is computed for every pixel and weighted by s- (0 where the
        // rods see nothing), so the pixel loop vectorises.
        let shift = self.purkinje.shift(lmsr);
        (self.rods.apply(shift), self.rods.luminance(shift))
    }

    /// `(hdr, Y(hdr), s+)` of one rendering, from the pixel's cone and rod terms.
    #[inline(always)]
    fn one(
        &self,
        r: &Rendering,
        lmsr: [f32; 4],
        y: f32,
        (cc, ycc): ([f32; 3], f32),
        (cr, ycr): ([f32; 3], f32),
    ) -> ([f32; 3], f32, f32) {
        let (smc, sp) = if self.mode == Mode::Scotopic {
            (0.0, 1.0)
        } else {
            (r.cones.minus(y), r.cones.plus(y))
        };
        let smr = if self.mode == Mode::Photopic {
            0.0
        } else {
            r.rods.minus(lmsr[3])
        };
        let hdr = [
            cc[0] * smc + cr[0] * smr,
            cc[1] * smc + cr[1] * smr,
            cc[2] * smc + cr[2] * smr,
        ];
        let lum = ycc * smc + ycr * smr;
        (hdr, lum, sp)
    }

    /// Algorithm 1 at `l(inf)` and the kappa of Eq. 25 for one pixel `[L, M, S, R]` of
    /// photopic luminance `y`.
    #[inline(always)]
    pub fn pixel(&self, lmsr: [f32; 4], y: f32) -> PixelOut {
        match &self.now {
            None => self.pixel_adapted(lmsr, y),
            Some(now) => self.pixel_adapting(now, lmsr, y),
        }
    }

    /// The cone contribution `(c_cones, Y(c_cones))` (zero in scotopic mode).
    #[inline(always)]
    fn cones(&self, lmsr: [f32; 4]) -> ([f32; 3], f32) {
        let lms = [lmsr[0], lmsr[1], lmsr[2]];
        if self.mode == Mode::Scotopic {
            ([0.0; 3], 0.0)
        } else {
            (self.cones.apply(lms), self.cones.luminance(lms))
        }
    }

    /// [`Kernel::pixel`] when `now` is `None` (kappa = 1): one rendering.
    #[inline(always)]
    pub fn pixel_adapted(&self, lmsr: [f32; 4], y: f32) -> PixelOut {
        let (cones, rods) = (self.cones(lmsr), self.rod_term(lmsr));
        let (hdr, lum, sp) = self.one(&self.goal, lmsr, y, cones, rods);
        let visible = lum > 0.0;
        PixelOut {
            hdr,
            lum,
            post: if visible { sp } else { 0.0 },
            kappa: if visible { 1.0 } else { 0.0 },
        }
    }

    /// [`Kernel::pixel`] with the current rendering `now` (the video rule).
    #[inline(always)]
    pub fn pixel_adapting(&self, now: &Rendering, lmsr: [f32; 4], y: f32) -> PixelOut {
        let (cones, rods) = (self.cones(lmsr), self.rod_term(lmsr));
        let (hdr, lum, sp) = self.one(&self.goal, lmsr, y, cones, rods);
        let (_, lum_t, sp_t) = self.one(now, lmsr, y, cones, rods);
        let num = lum_t.max(0.0) * sp_t;
        // Selects, not branches: a pixel with no luminance at l(inf) gets post = kappa = 0.
        let visible = lum > 0.0;
        let safe = if visible { lum } else { 1.0 };
        PixelOut {
            hdr,
            lum,
            post: if visible { num / safe } else { 0.0 },
            kappa: if visible { num / (safe * sp) } else { 0.0 },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{Purkinje, Scaling};
    use crate::render::display::{DisplayModel, DisplayParams};

    #[test]
    fn f32_scaling_matches_the_model_reference() {
        let p = ScalingParams::default();
        for l in [1e-5, 3e-3, 0.4, 25.0] {
            let s = Scaling::new(&p, l).unwrap();
            let f = ScaleF32::new(&p, l).unwrap();
            for i in -400..=800 {
                let x = l * 10f64.powf(i as f64 / 100.0);
                let (want_m, want_p) = (s.minus(x), s.plus(x));
                let (got_m, got_p) = (f64::from(f.minus(x as f32)), f64::from(f.plus(x as f32)));
                // Near the breakpoints f32 rounding of x moves the taper by ~1e-6 relative.
                assert!(
                    (got_m - want_m).abs() < 2e-4,
                    "s-({x}) l={l}: {got_m} vs {want_m}"
                );
                assert!(
                    (got_p / want_p - 1.0).abs() < 2e-4,
                    "s+({x}) l={l}: {got_p} vs {want_p}"
                );
            }
        }
        let f = ScaleF32::new(&p, 1.0).unwrap();
        assert_eq!(f.minus(f32::NAN), 0.0);
        assert_eq!(f.plus(f32::NAN), 1.0);
        assert!(ScaleF32::new(&p, 0.0).is_err());
    }

    #[test]
    fn f32_purkinje_matches_the_model_reference() {
        for sat in [RodSaturation::None, RodSaturation::default()] {
            let params = PurkinjeParams {
                rod_saturation: sat,
                ..PurkinjeParams::default()
            };
            for area in [3.1, 19.6, 44.0] {
                let reference = Purkinje::new(params, area).unwrap();
                let fast = PurkinjeF32::new(&params, area).unwrap();
                for lmsr in [
                    [0.0, 0.0, 0.0, 1.0],
                    [2.0, 1.0, 0.5, 4.0],
                    [1e-3, 8e-4, 5e-4, 2.4e-3],
                    [1000.0, 870.0, 560.0, 2465.0],
                    [-1.0, 0.2, f32::NAN, 0.05],
                ] {
                    let want =
                        reference.shift(lmsr.map(|v| if v.is_nan() { 0.0 } else { f64::from(v) }));
                    let got = fast.shift(lmsr);
                    for c in 0..3 {
                        let tol = 1e-5 * want[c].abs().max(1e-6 * lmsr[3].abs() as f64);
                        assert!(
                            (f64::from(got[c]) - want[c]).abs() <= tol.max(1e-9),
                            "{sat:?} {area} {lmsr:?} ch {c}: {} vs {}",
                            got[c],
                            want[c]
                        );
                    }
                }
                assert_eq!(fast.shift([1.0, 2.0, 3.0, 0.0]), [0.0; 3]);
            }
        }
    }

    fn kernel(mode: Mode, goal: (f64, f64), now: Option<(f64, f64)>) -> Kernel {
        let d = DisplayModel::new(DisplayParams::default()).unwrap();
        let rendering = |(c, r): (f64, f64)| Rendering {
            cones: ScaleF32::new(&ScalingParams::default(), c).unwrap(),
            rods: ScaleF32::new(&ScalingParams::default(), r).unwrap(),
        };
        Kernel {
            cones: d.pixel_matrix(d.reference_gains()),
            rods: d.pixel_matrix(d.reference_gains()),
            purkinje: PurkinjeF32::new(&PurkinjeParams::default(), 20.0).unwrap(),
            goal: rendering(goal),
            now: now.map(rendering),
            mode,
        }
    }

    /// A D65 grey of luminance y (L, M, S per cd/m^2 from `display::D65_LMS`; R = 2.465 Y).
    fn grey(y: f32) -> [f32; 4] {
        [1.011937 * y, 0.866617 * y, 0.555807 * y, 2.465 * y]
    }

    #[test]
    fn adapted_kappa_is_one_and_photopic_grey_is_neutral() {
        // A 10 cd/m^2 grey, viewer adapted to l = (0.25, 0.6): well inside the window.
        let k = kernel(Mode::Photopic, (0.25, 0.6), None);
        let o = k.pixel(grey(10.0), 10.0);
        assert_eq!(o.kappa, 1.0);
        for c in o.hdr {
            assert!((c - 10.0).abs() < 1e-3, "{:?}", o.hdr);
        }
        assert!((o.lum - 10.0).abs() < 1e-3 && (o.post - 1.0).abs() < 1e-6);
        // The same thresholds given as "now" give the same kappa of 1 (up to rounding).
        let k2 = kernel(Mode::Full, (0.25, 0.6), Some((0.25, 0.6)));
        let o2 = k2.pixel(grey(10.0), 10.0);
        assert!((o2.kappa - 1.0).abs() < 1e-6);
    }

    #[test]
    fn below_threshold_is_black_and_kappa_follows_the_taper() {
        // Goal thresholds put the grey fully visible; the current cone threshold (1.0) puts
        // Y = 0.5 inside the taper: kappa = s-(0.5, 1.0) exactly (rods off: photopic).
        let k = kernel(Mode::Photopic, (0.01, 0.01), Some((1.0, 0.01)));
        let o = k.pixel(grey(0.5), 0.5);
        let want = Scaling::new(&ScalingParams::default(), 1.0)
            .unwrap()
            .minus(0.5);
        assert!(
            (f64::from(o.kappa) - want).abs() < 1e-4,
            "{} vs {want}",
            o.kappa
        );
        // Below t0 of the goal rendering: nothing visible, post 0.
        let k = kernel(Mode::Photopic, (10.0, 10.0), None);
        let o = k.pixel(grey(0.05), 0.05);
        assert_eq!((o.lum, o.post, o.kappa), (0.0, 0.0, 0.0));
    }

    #[test]
    fn rods_add_a_blue_green_term_in_the_dark() {
        // 0.01 cd/m^2 grey, thresholds low enough that both classes are fully visible.
        let full = kernel(Mode::Full, (1e-4, 1e-4), None).pixel(grey(0.01), 0.01);
        let cones = kernel(Mode::Photopic, (1e-4, 1e-4), None).pixel(grey(0.01), 0.01);
        let rods = kernel(Mode::Scotopic, (1e-4, 1e-4), None).pixel(grey(0.01), 0.01);
        for i in 0..3 {
            assert!((full.hdr[i] - cones.hdr[i] - rods.hdr[i]).abs() < 1e-6);
        }
        // Rod term: more blue and green than red relative to the neutral cone term.
        let [r, g, b] = rods.hdr;
        assert!(b > r && g > r, "{:?}", rods.hdr);
        assert!(
            rods.lum > cones.lum,
            "rods dominate at 0.01 cd/m^2: {} {}",
            rods.lum,
            cones.lum
        );
        "full".parse::<Mode>().unwrap();
        assert!("mesopic"
            .parse::<Mode>()
            .unwrap_err()
            .contains("expected full"));
    }
}
