//! The Purkinje rod contribution (paper Appendix 1, Eq. 27-32; Kirk & O'Brien 2011 after Cao et
//! al. 2008), read as model.md section 5 fixes it, plus a documented rod-saturation factor.
//!
//! Input: one pixel's LMSR in luminance-like units (model.md section 0): L, M, S in cd/m^2
//! (Stockman & Sharpe fundamentals x 683 lm/W), R in scotopic cd/m^2. Output: the rod-induced
//! shift `(dL, dM, dS)` in the same cd/m^2 units, to be added to the cone signal
//! (`c_rods = M_lms * shift`, model.md section 4).
//!
//! Steps, with `A` the pupil area in mm^2 (see [`super::pupil`]):
//! 1. trolands: `q_c = c * A` for c in L, M, S; `q_rod = R * A * f_sat(R)`;
//! 2. Eq. 27: `g_c = (1 + 0.33 (q_c + kappa_c q_rod))^-0.5 / m_c`;
//! 3. Eq. 29-31: `o1 = x k1 (rho1 g_M - rho2 g_L) q_rod`,
//!    `o2 = y (rho3 g_S - k1 rho4 (alpha g_L + (1 - alpha) g_M)) q_rod`,
//!    `o3 = z (alpha g_L + (1 - alpha) g_M) q_rod`;
//! 4. Eq. 32 with the inverse of the opponent matrix of Eq. 28: `dM = (o1 + o3) / 2`,
//!    `dL = (o3 - o1) / 2`, `dS = o2 + o3` (trolands);
//! 5. back to cd/m^2: divide by the same `A`.
//!
//! Rod saturation. The printed equations keep the rods active in daylight: a D65 grey at
//! 1000 cd/m^2 seen through a 2.5 mm pupil gets a rod term of 14% of its cone luminance. The
//! factor `f_sat` on `q_rod` (see [`RodSaturation`]) is the steady-state fraction of unbleached
//! rhodopsin of Hunt's bleaching kinetics, `0.04 / (0.04 + R)` with R in scotopic cd/m^2, the
//! `B_rod` that Pattanaik et al. 2000 (and pfstmo_pattanaik00) use. It is evaluated on the
//! pixel's own R (the retinal location's steady state). With it the rod term of that grey is
//! 3e-6 of the cone luminance; at 0.1 cd/m^2 the rods still give about 40% of the luminance, at
//! 1 cd/m^2 about 4%.
//!
//! Negative channel values (noise through the RGBP->LMSR matrix) and NaN count as 0: light is
//! never negative, and `1 + 0.33 q` must stay positive for the square root.

use crate::error::PipelineError;

use super::pupil::PupilModel;

/// How the rod signal fades when rods saturate at high light levels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RodSaturation {
    /// Eq. 27-32 as printed: no saturation (the rods stay active in daylight).
    None,
    /// `q_rod *= h / (h + R)`, R the pixel's scotopic luminance in scotopic cd/m^2: the
    /// steady-state unbleached rhodopsin fraction of Hunt's kinetics as Pattanaik et al. 2000
    /// use it (`B_rod = 0.04 / (0.04 + A_rod)`, h = 0.04 cd/m^2).
    UnbleachedFraction {
        /// The scotopic luminance at which half of the rod signal remains, scotopic cd/m^2.
        half_saturation: f64,
    },
}

impl Default for RodSaturation {
    fn default() -> Self {
        // Pattanaik et al. 2000, Eq. 6 (B_rod), the value pfstmo_pattanaik00 uses.
        RodSaturation::UnbleachedFraction {
            half_saturation: 0.04,
        }
    }
}

impl RodSaturation {
    /// The factor on `q_rod` for a pixel of scotopic luminance `r` (scotopic cd/m^2, >= 0).
    pub fn factor(self, r: f64) -> f64 {
        match self {
            RodSaturation::None => 1.0,
            RodSaturation::UnbleachedFraction { half_saturation } => {
                half_saturation / (half_saturation + r.max(0.0))
            }
        }
    }
}

/// Every constant of Eq. 27-32. `Default` is the paper's values (model.md section 5).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PurkinjeParams {
    /// The 0.33 that scales the bracket of Eq. 27 (cone gain control sensitivity per troland).
    pub gain: f64,
    /// The exponent of Eq. 27 (-0.5: square-root gain control).
    pub gain_exponent: f64,
    /// kappa_L, kappa_M, kappa_S of Eq. 27: how much the rod signal loads each cone pathway's
    /// gain control (0.33, 0.33, 0.5).
    pub kappa: [f64; 3],
    /// m_L, m_M, m_S of Eq. 27: the maxima of the cone fundamentals Kirk & O'Brien used
    /// (0.637, 0.392, 1.606).
    pub m: [f64; 3],
    /// x of Eq. 29: weight of the rod signal in the L-M opponent channel (15).
    pub x: f64,
    /// y of Eq. 30: weight of the rod signal in the S-(L+M) opponent channel (15).
    pub y: f64,
    /// z of Eq. 31: weight of the rod signal in the luminance channel (4 in this paper; Kirk &
    /// O'Brien print 5).
    pub z: f64,
    /// rho_1..rho_4 of Eq. 29-30: cone-pathway weights (1.111, 0.939, 0.4, 0.6).
    pub rho: [f64; 4],
    /// alpha of Eq. 30-31: the L share of the L+M luminance pathway (0.619).
    pub alpha: f64,
    /// k1 of Eq. 29-30, left undefined by the paper: Kirk & O'Brien's kappa_1 = 0.25 (their
    /// printed rho4 = 0.15 is 0.25 x 0.6).
    pub k1: f64,
    /// The rod-saturation factor on `q_rod` (not in the paper; see the module docs).
    pub rod_saturation: RodSaturation,
}

impl Default for PurkinjeParams {
    fn default() -> Self {
        PurkinjeParams {
            gain: 0.33,
            gain_exponent: -0.5,
            kappa: [0.33, 0.33, 0.5],
            m: [0.637, 0.392, 1.606],
            x: 15.0,
            y: 15.0,
            z: 4.0,
            rho: [1.111, 0.939, 0.4, 0.6],
            alpha: 0.619,
            k1: 0.25,
            rod_saturation: RodSaturation::default(),
        }
    }
}

impl PurkinjeParams {
    /// Checks that every constant is finite and that the ones that divide or bound are positive.
    pub fn validate(&self) -> Result<(), PipelineError> {
        let all = [
            self.gain,
            self.gain_exponent,
            self.x,
            self.y,
            self.z,
            self.alpha,
            self.k1,
        ]
        .into_iter()
        .chain(self.kappa)
        .chain(self.m)
        .chain(self.rho);
        if all.into_iter().any(|v| !v.is_finite()) {
            return Err(PipelineError::value(
                "purkinje",
                "every constant must be finite",
            ));
        }
        if self.m.iter().any(|&m| m <= 0.0) {
            return Err(PipelineError::value(
                "purkinje.m",
                "the cone maxima must be positive",
            ));
        }
        if self.gain < 0.0 || self.kappa.iter().any(|&k| k < 0.0) {
            return Err(PipelineError::value(
                "purkinje.gain",
                "the gain and kappa must be >= 0 (Eq. 27 must stay positive)",
            ));
        }
        if !(0.0..=1.0).contains(&self.alpha) {
            return Err(PipelineError::value(
                "purkinje.alpha",
                "expected 0 <= alpha <= 1",
            ));
        }
        if let RodSaturation::UnbleachedFraction { half_saturation } = self.rod_saturation {
            if !(half_saturation.is_finite() && half_saturation > 0.0) {
                return Err(PipelineError::value(
                    "purkinje.rod_saturation",
                    format!("half saturation {half_saturation}; expected a positive cd/m^2"),
                ));
            }
        }
        Ok(())
    }
}

/// The Purkinje shift for one pupil area (one frame): checked constants, then per-pixel calls.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Purkinje {
    params: PurkinjeParams,
    area_mm2: f64,
}

impl Purkinje {
    /// Checks `params` and the pupil area (mm^2, finite and positive).
    pub fn new(params: PurkinjeParams, pupil_area_mm2: f64) -> Result<Self, PipelineError> {
        params.validate()?;
        if !(pupil_area_mm2.is_finite() && pupil_area_mm2 > 0.0) {
            return Err(PipelineError::value(
                "pupil_area",
                format!("{pupil_area_mm2} mm^2; expected a positive area"),
            ));
        }
        Ok(Purkinje {
            params,
            area_mm2: pupil_area_mm2,
        })
    }

    /// The shift with the pupil of `model` for an adapting luminance in cd/m^2.
    pub fn for_adapting_luminance(
        params: PurkinjeParams,
        model: PupilModel,
        adapting_luminance: f64,
    ) -> Result<Self, PipelineError> {
        Purkinje::new(params, model.area_mm2(adapting_luminance))
    }

    /// The pupil area in mm^2.
    pub fn pupil_area_mm2(&self) -> f64 {
        self.area_mm2
    }

    /// The constants.
    pub fn params(&self) -> &PurkinjeParams {
        &self.params
    }

    /// The rod-induced LMS shift `[dL, dM, dS]` in cd/m^2 of one pixel `[L, M, S, R]`
    /// (cd/m^2, scotopic cd/m^2). Zero rods give exactly zero shift.
    pub fn shift(&self, lmsr: [f64; 4]) -> [f64; 3] {
        let p = &self.params;
        let a = self.area_mm2;
        // f64::max maps NaN to the other operand, so NaN inputs count as 0 as documented.
        let [l, m, s, r] = lmsr.map(|v| v.max(0.0));
        let q_rod = r * a * p.rod_saturation.factor(r);
        let q = [l * a, m * a, s * a];
        // Eq. 27 for L, M, S.
        let g: [f64; 3] = std::array::from_fn(|i| {
            (1.0 + p.gain * (q[i] + p.kappa[i] * q_rod)).powf(p.gain_exponent) / p.m[i]
        });
        let [g_l, g_m, g_s] = g;
        let lum = p.alpha * g_l + (1.0 - p.alpha) * g_m;
        // Eq. 29-31.
        let o1 = p.x * p.k1 * (p.rho[0] * g_m - p.rho[1] * g_l) * q_rod;
        let o2 = p.y * (p.rho[2] * g_s - p.k1 * p.rho[3] * lum) * q_rod;
        let o3 = p.z * lum * q_rod;
        // Eq. 32: the inverse of Eq. 28, then back from trolands to cd/m^2.
        let d_l = 0.5 * (o3 - o1);
        let d_m = 0.5 * (o1 + o3);
        let d_s = o2 + o3;
        [d_l / a, d_m / a, d_s / a]
    }

    /// [`Purkinje::shift`] on f32 pixels (computed in f64).
    #[inline]
    pub fn shift_f32(&self, lmsr: [f32; 4]) -> [f32; 3] {
        self.shift(lmsr.map(f64::from)).map(|v| v as f32)
    }

    /// The shift of whole planes: `lmsr` holds the L, M, S, R planes, `out` receives dL, dM,
    /// dS. All seven slices must have one length. Allocates nothing.
    pub fn apply(&self, lmsr: [&[f32]; 4], out: [&mut [f32]; 3]) -> Result<(), PipelineError> {
        let n = lmsr[0].len();
        if lmsr.iter().any(|p| p.len() != n) || out.iter().any(|p| p.len() != n) {
            return Err(PipelineError::geometry(
                "purkinje planes",
                "the L, M, S, R inputs and the three outputs must have the same length",
            ));
        }
        let [o_l, o_m, o_s] = out;
        for i in 0..n {
            let [d_l, d_m, d_s] = self.shift_f32([lmsr[0][i], lmsr[1][i], lmsr[2][i], lmsr[3][i]]);
            o_l[i] = d_l;
            o_m[i] = d_m;
            o_s[i] = d_s;
        }
        Ok(())
    }
}

/// Photopic luminance of an LMS triple, cd/m^2: `Y = 0.689903 L + 0.348322 M` (CIE 2006 V from
/// the Stockman & Sharpe 2 deg fundamentals, model.md section 0).
pub fn luminance_of_lms(lms: [f64; 3]) -> f64 {
    0.689903 * lms[0] + 0.348322 * lms[1]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// LMS of D65 per cd/m^2 of Y: the Stockman & Sharpe 2 deg energy fundamentals (peak 1)
    /// integrated against the CIE D65 SPD at 1 nm (390-780 nm) and scaled so that
    /// Y = 0.689903 L + 0.348322 M = 1: L = 1.011937, M = 0.866617, S = 0.555807.
    /// (Check: 0.689903 * 1.011937 + 0.348322 * 0.866617 = 0.698139 + 0.301862 = 1.000001.)
    const D65_LMS: [f64; 3] = [1.011937, 0.866617, 0.555807];
    /// D65's scotopic/photopic ratio (CIE 1951 V' x 1700 over CIE 1924 V x 683): 2.465, as
    /// model.md uses it. (Against the CIE 2006 V of model.md's Y it would be 2.331.)
    const D65_R_OVER_Y: f64 = 2.465;

    fn d65_grey(y: f64) -> [f64; 4] {
        [
            D65_LMS[0] * y,
            D65_LMS[1] * y,
            D65_LMS[2] * y,
            D65_R_OVER_Y * y,
        ]
    }

    fn paper_as_printed() -> PurkinjeParams {
        PurkinjeParams {
            rod_saturation: RodSaturation::None,
            ..PurkinjeParams::default()
        }
    }

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol * b.abs().max(1e-12)
    }

    #[test]
    fn zero_rods_give_zero_shift() {
        let p = Purkinje::new(PurkinjeParams::default(), 12.0).unwrap();
        for lms in [[0.0, 0.0, 0.0], [1.0, 2.0, 3.0], [1e4, 1e4, 1e4]] {
            assert_eq!(p.shift([lms[0], lms[1], lms[2], 0.0]), [0.0, 0.0, 0.0]);
        }
    }

    #[test]
    fn known_answer_rods_only_unit_pupil() {
        // L = M = S = 0, R = 1, A = 1 mm^2, no saturation: q = (0, 0, 0), q_rod = 1.
        // Eq. 27: g_L = (1 + 0.33 * 0.33)^-0.5 / 0.637 = 1.1089^-0.5 / 0.637
        //             = 0.949633 / 0.637 = 1.490783
        //         g_M = 0.949633 / 0.392 = 2.422522
        //         g_S = (1 + 0.33 * 0.5)^-0.5 / 1.606 = 0.926482 / 1.606 = 0.576888
        // mix = 0.619 * 1.490783 + 0.381 * 2.422522 = 0.922795 + 0.922981 = 1.845775
        // o1 = 15 * 0.25 * (1.111 * 2.422522 - 0.939 * 1.490783) = 3.75 * 1.291577 = 4.843414
        // o2 = 15 * (0.4 * 0.576888 - 0.25 * 0.6 * 1.845775) = 15 * -0.046111 = -0.691667
        // o3 = 4 * 1.845775 = 7.383102
        // dL = (7.383102 - 4.843414) / 2 = 1.269844; dM = (4.843414 + 7.383102) / 2 = 6.113258;
        // dS = -0.691667 + 7.383102 = 6.691435.
        let p = Purkinje::new(paper_as_printed(), 1.0).unwrap();
        let d = p.shift([0.0, 0.0, 0.0, 1.0]);
        for (got, want) in d.iter().zip([1.269844, 6.113258, 6.691435]) {
            assert!(close(*got, want, 2e-6), "{d:?}");
        }
    }

    #[test]
    fn known_answer_with_cones_and_half_mm2_pupil() {
        // L, M, S, R = 2, 1, 0.5, 4 cd/m^2, A = 0.5 mm^2, no saturation:
        // q = (1, 0.5, 0.25), q_rod = 2.
        // g_L = (1 + 0.33 (1 + 0.66))^-0.5 / 0.637 = 1.5478^-0.5 / 0.637 = 1.261837
        // g_M = (1 + 0.33 (0.5 + 0.66))^-0.5 / 0.392 = 1.3828^-0.5 / 0.392 = 2.169373
        // g_S = (1 + 0.33 (0.25 + 1))^-0.5 / 1.606 = 1.4125^-0.5 / 1.606 = 0.523914
        // mix = 0.619 * 1.261837 + 0.381 * 2.169373 = 1.607608
        // o1 = 3.75 * (1.111 * 2.169373 - 0.939 * 1.261837) * 2 = 9.189816
        // o2 = 15 * (0.4 * 0.523914 - 0.15 * 1.607608) * 2 = -0.947265
        // o3 = 4 * 1.607608 * 2 = 12.860864
        // dLMS (td) = (1.835524, 11.025340, 11.913599); / 0.5 mm^2 = (3.671048, 22.050681,
        // 23.827199) cd/m^2.
        let p = Purkinje::new(paper_as_printed(), 0.5).unwrap();
        let d = p.shift([2.0, 1.0, 0.5, 4.0]);
        for (got, want) in d.iter().zip([3.671048, 22.050681, 23.827199]) {
            assert!(close(*got, want, 2e-6), "{d:?}");
        }
    }

    #[test]
    fn known_answer_with_rod_saturation() {
        // L, M, S, R = 0.004, 0.003, 0.002, 0.01, A = 40 mm^2, default saturation:
        // f = 0.04 / (0.04 + 0.01) = 0.8, q = (0.16, 0.12, 0.08), q_rod = 0.01 * 40 * 0.8 = 0.32.
        // g = (1.505277, 2.461055, 0.599382), mix = 1.869428,
        // o = (1.584932, -0.195175, 2.392868), dLMS (td) = (0.403968, 1.988900, 2.197693),
        // / 40 = (0.010099, 0.049722, 0.054942) cd/m^2.
        let p = Purkinje::new(PurkinjeParams::default(), 40.0).unwrap();
        let d = p.shift([0.004, 0.003, 0.002, 0.01]);
        for (got, want) in d.iter().zip([0.010099, 0.049722, 0.054942]) {
            assert!(close(*got, want, 5e-5), "{d:?}");
        }
    }

    #[test]
    fn scotopic_shift_is_blue_green_and_grows_with_rods() {
        // Scotopic greys, 1e-5 to 1e-2 cd/m^2, pupil for each luminance (Pokorny & Smith).
        let cone_ratio = D65_LMS[2] / (D65_LMS[0] + D65_LMS[1]);
        let mut prev_y = 0.0;
        for i in 0..=30 {
            let y = 10f64.powf(-5.0 + i as f64 / 10.0);
            let p = Purkinje::for_adapting_luminance(
                PurkinjeParams::default(),
                PupilModel::PokornySmith,
                y,
            )
            .unwrap();
            let d = p.shift(d65_grey(y));
            let ratio = d[2] / (d[0] + d[1]);
            // The rod shift is far bluer than the grey's own cones (0.296), and it adds much
            // more M than L (the green of the blue-green cast).
            assert!(
                ratio > 2.0 * cone_ratio,
                "y={y}: S/(L+M) {ratio} vs {cone_ratio}"
            );
            assert!(d[1] > 3.0 * d[0], "y={y}: dM {} dL {}", d[1], d[0]);
            let dy = luminance_of_lms([d[0], d[1], d[2]]);
            assert!(
                dy > prev_y,
                "rod term must grow with the rod signal at y={y}"
            );
            prev_y = dy;
        }
        // With the pupil fixed, more rod signal alone (cones unchanged) also grows the shift.
        let p = Purkinje::new(PurkinjeParams::default(), 40.0).unwrap();
        let mut prev = 0.0;
        for i in 1..=40 {
            let r = 1e-4 * i as f64;
            let dy = luminance_of_lms({
                let d = p.shift([1e-4, 1e-4, 1e-4, r]);
                [d[0], d[1], d[2]]
            });
            assert!(dy > prev);
            prev = dy;
        }
    }

    #[test]
    fn photopic_rod_term_is_under_two_percent() {
        // D65 grey at 1000 cd/m^2: LMS = (1011.937, 866.617, 555.807), R = 2465 scotopic
        // cd/m^2, Pokorny & Smith pupil 2.499 mm (4.905 mm^2).
        let y = 1000.0;
        let p = Purkinje::for_adapting_luminance(
            PurkinjeParams::default(),
            PupilModel::PokornySmith,
            y,
        )
        .unwrap();
        let d = p.shift(d65_grey(y));
        let rod_y = luminance_of_lms([d[0], d[1], d[2]]);
        let cone_y = luminance_of_lms(D65_LMS.map(|v| v * y));
        assert!((cone_y - y).abs() < 1e-2);
        assert!(
            rod_y >= 0.0 && rod_y < 0.02 * cone_y,
            "rod {rod_y} cone {cone_y}"
        );
        // The printed equations without saturation fail this by far (about 14%): the factor
        // is what makes daylight render like the cones alone.
        let raw = Purkinje::new(paper_as_printed(), p.pupil_area_mm2()).unwrap();
        let d = raw.shift(d65_grey(y));
        let raw_y = luminance_of_lms([d[0], d[1], d[2]]);
        assert!(raw_y > 0.1 * cone_y, "as printed: {raw_y}");
    }

    #[test]
    fn bad_values_are_errors_or_zero_not_panics() {
        assert!(Purkinje::new(PurkinjeParams::default(), 0.0).is_err());
        assert!(Purkinje::new(PurkinjeParams::default(), f64::NAN).is_err());
        let bad = PurkinjeParams {
            m: [0.637, 0.0, 1.606],
            ..PurkinjeParams::default()
        };
        assert!(Purkinje::new(bad, 1.0).is_err());
        let bad = PurkinjeParams {
            rod_saturation: RodSaturation::UnbleachedFraction {
                half_saturation: -1.0,
            },
            ..PurkinjeParams::default()
        };
        assert!(Purkinje::new(bad, 1.0).is_err());
        let p = Purkinje::new(PurkinjeParams::default(), 10.0).unwrap();
        assert_eq!(p.shift([f64::NAN, -1.0, 0.0, -5.0]), [0.0, 0.0, 0.0]);
        assert!(p
            .shift([-1.0, f64::NAN, -2.0, 1.0])
            .iter()
            .all(|v| v.is_finite()));
    }

    #[test]
    fn planes_match_pixels_and_check_lengths() {
        let p = Purkinje::new(PurkinjeParams::default(), 20.0).unwrap();
        let l = [0.01f32, 0.1, 1.0];
        let m = [0.02f32, 0.05, 0.8];
        let s = [0.005f32, 0.02, 0.5];
        let r = [0.03f32, 0.2, 2.0];
        let (mut a, mut b, mut c) = ([0f32; 3], [0f32; 3], [0f32; 3]);
        p.apply([&l, &m, &s, &r], [&mut a, &mut b, &mut c]).unwrap();
        for i in 0..3 {
            assert_eq!([a[i], b[i], c[i]], p.shift_f32([l[i], m[i], s[i], r[i]]));
        }
        let mut short = [0f32; 2];
        assert!(p
            .apply([&l, &m, &s, &r], [&mut a, &mut b, &mut short])
            .is_err());
    }
}
