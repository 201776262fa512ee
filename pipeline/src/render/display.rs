//! The display side of rendering (paper section 4, model.md sections 4 and 8): the display
//! matrix `M` as plain numbers, the von Kries white balance toward the display white, and the
//! matrices the per-pixel pass applies.
//!
//! Units. `M_lms` (the first three columns of the display calibration's `M`) maps LMS to
//! linear display RGB. The paper's `M` was made for another normalisation of the cone
//! fundamentals than ours (Stockman & Sharpe, peak 1, times 683): with our units it maps a
//! D65 white to RGB (-0.01, 0.30, 0.09), a green. So the contributions are taken "toward the
//! display white" (model.md section 8) by von Kries gains in LMS: the display white is
//! `w = M_lms^-1 (1, 1, 1)`, and an adopted white `e` (unit luminance) maps to it by
//! `diag(w / e)`. The contributions are then
//!
//! ```text
//! c_cones = M_lms diag(w / e_scene) [L, M, S]      (white balance of Algorithm 1)
//! c_rods  = M_lms diag(w / e_ref) purkinje(b_e)     (reference white only, not balanced)
//! ```
//!
//! in "display-white cd/m^2": RGB (1, 1, 1) is the display white at 1 cd/m^2, and the
//! luminance of an RGB vector is `y_rgb . c` with `y_rgb = (0.689903, 0.348322, 0) M_lms^-1 /
//! Y(w)` (so `y_rgb . (1, 1, 1) = 1`). The rod term keeps Algorithm 1's rule (no scene white
//! balance, so grey-world cannot remove the night-time blue-green cast), but goes through the
//! reference gains (D65, the white the model's units are anchored to), or `M_lms` would give it
//! a negative red. `docs/model.md` records this reading.

use crate::error::PipelineError;

/// LMS of D65 per cd/m^2 of Y (Stockman & Sharpe 2 deg energy fundamentals, peak 1, times
/// 683, against the CIE D65 SPD; `docs/model.md`, "Units and reference numbers"): the
/// reference white of the model's units.
pub const D65_LMS: [f64; 3] = [1.011937, 0.866617, 0.555807];

/// Photopic luminance weights on L and M (CIE 2006 V from LMS, model.md section 0).
const Y_L: f64 = 0.689903;
/// See [`Y_L`].
const Y_M: f64 = 0.348322;

/// The display encoding from linear light to code values.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Transfer {
    /// IEC 61966-2-1 sRGB.
    Srgb,
    /// `encoded = linear^(1 / gamma)`.
    Gamma(f64),
    /// No encoding.
    Linear,
}

impl Transfer {
    /// Encodes one linear value in [0, 1] (clamped) to [0, 1], in f64 (the reference the
    /// encoder's table is built from and tested with).
    pub fn encode(self, v: f64) -> f64 {
        let v = v.clamp(0.0, 1.0);
        match self {
            // IEC 61966-2-1: linear toe below 0.0031308, then 1.055 v^(1/2.4) - 0.055.
            Transfer::Srgb => {
                if v <= 0.003_130_8 {
                    12.92 * v
                } else {
                    1.055 * v.powf(1.0 / 2.4) - 0.055
                }
            }
            Transfer::Gamma(g) => v.powf(1.0 / g),
            Transfer::Linear => v,
        }
    }

    /// The inverse of [`Transfer::encode`] (for tests and tools reading rendered images).
    pub fn decode(self, e: f64) -> f64 {
        let e = e.clamp(0.0, 1.0);
        match self {
            Transfer::Srgb => {
                if e <= 0.040_45 {
                    e / 12.92
                } else {
                    ((e + 0.055) / 1.055).powf(2.4)
                }
            }
            Transfer::Gamma(g) => e.powf(g),
            Transfer::Linear => e,
        }
    }
}

/// The display as the renderer needs it: plain numbers from the calibration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DisplayParams {
    /// LMSR -> linear display RGB, rows R, G, B, columns L, M, S, R (paper Eq. 10; only the
    /// first three columns are used, model.md section 4).
    pub m: [[f64; 4]; 3],
    /// The encoding of linear RGB.
    pub transfer: Transfer,
    /// Luminance of full white, cd/m^2 (used by the `none` tone mapping: scene cd/m^2 shown
    /// 1:1 up to the display's peak).
    pub peak_luminance: f64,
}

impl Default for DisplayParams {
    /// The paper's Apple Cinema HD matrix (Appendix 2), sRGB, 100 cd/m^2 (the shipped default
    /// calibration `calibration/data/apple-cinema-hd.toml`).
    fn default() -> Self {
        DisplayParams {
            m: [
                [0.65216, -0.75068, -0.03467, 0.19764],
                [-0.01482, 0.36133, 0.00046, 0.09840],
                [0.06301, -0.19355, 0.35516, 0.31689],
            ],
            transfer: Transfer::Srgb,
            peak_luminance: 100.0,
        }
    }
}

/// How the cone contribution is white balanced (von Kries in LMS toward the display white).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum WhiteBalance {
    /// No scene white balance: the viewer is taken as adapted to the reference white D65
    /// ([`D65_LMS`]). The default: the model's units are anchored to D65, and a fixed white
    /// keeps a dimming or tinted scene from being "corrected" away frame by frame.
    #[default]
    Reference,
    /// A fixed adopted white given as its LMS (any scale; e.g. a calibrated illuminant).
    Fixed([f64; 3]),
    /// Grey world: the adopted white is the mean LMS of the frame's unsaturated pixels.
    GreyWorld,
}

/// White balance settings: the illuminant estimate and the degree of adaptation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WhiteBalanceParams {
    pub mode: WhiteBalance,
    /// Degree of adaptation D in [0, 1] (CIECAM02's D, given directly): the gains are
    /// `D * w/e + (1 - D) * w/e_ref`. 1 = complete adaptation to the estimate.
    pub degree: f64,
}

impl Default for WhiteBalanceParams {
    fn default() -> Self {
        WhiteBalanceParams {
            mode: WhiteBalance::Reference,
            // Complete adaptation: with the reference white the degree has no effect anyway.
            degree: 1.0,
        }
    }
}

/// The display model derived once from [`DisplayParams`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DisplayModel {
    /// `M_lms`.
    m_lms: [[f64; 3]; 3],
    /// Display white in LMS, `M_lms^-1 (1, 1, 1)`.
    white: [f64; 3],
    /// Luminance row on display-white RGB, `(Y_L, Y_M, 0) M_lms^-1 / Y(white)`.
    y_rgb: [f64; 3],
    params: DisplayParams,
}

/// A 3x3 matrix in f32 for the pixel kernels, with its luminance row.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PixelMatrix {
    /// LMS -> display-white RGB.
    pub m: [[f32; 3]; 3],
    /// LMS -> display luminance (`y_rgb . m`), so the luminance costs one dot product.
    pub y: [f32; 3],
}

impl PixelMatrix {
    /// `m * v`.
    #[inline(always)]
    pub fn apply(&self, v: [f32; 3]) -> [f32; 3] {
        // Written out (no `array::from_fn`): this runs per pixel and must inline.
        let m = &self.m;
        [
            m[0][0] * v[0] + m[0][1] * v[1] + m[0][2] * v[2],
            m[1][0] * v[0] + m[1][1] * v[1] + m[1][2] * v[2],
            m[2][0] * v[0] + m[2][1] * v[1] + m[2][2] * v[2],
        ]
    }
    /// Display luminance of `m * v`.
    #[inline(always)]
    pub fn luminance(&self, v: [f32; 3]) -> f32 {
        self.y[0] * v[0] + self.y[1] * v[1] + self.y[2] * v[2]
    }
}

fn invert3(m: &[[f64; 3]; 3]) -> Option<[[f64; 3]; 3]> {
    let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
    let scale = m.iter().flatten().fold(0.0f64, |a, v| a.max(v.abs()));
    // Why 1e-9: a display matrix whose determinant is that small relative to its entries
    // cubed has (numerically) dependent primaries and cannot be inverted meaningfully.
    if !(det.is_finite() && det.abs() > 1e-9 * scale * scale * scale) {
        return None;
    }
    let c =
        |r0: usize, r1: usize, c0: usize, c1: usize| m[r0][c0] * m[r1][c1] - m[r0][c1] * m[r1][c0];
    let adj = [
        [c(1, 2, 1, 2), -c(0, 2, 1, 2), c(0, 1, 1, 2)],
        [-c(1, 2, 0, 2), c(0, 2, 0, 2), -c(0, 1, 0, 2)],
        [c(1, 2, 0, 1), -c(0, 2, 0, 1), c(0, 1, 0, 1)],
    ];
    Some(adj.map(|row| row.map(|v| v / det)))
}

fn lum(v: [f64; 3]) -> f64 {
    Y_L * v[0] + Y_M * v[1]
}

impl DisplayModel {
    /// Checks the display numbers and derives the display white and luminance row. Errors:
    /// non-finite entries, a singular `M_lms`, a display white outside the positive LMS
    /// octant, a bad peak luminance or gamma.
    pub fn new(params: DisplayParams) -> Result<Self, PipelineError> {
        if params.m.iter().flatten().any(|v| !v.is_finite()) {
            return Err(PipelineError::value(
                "display.m",
                "the display matrix has a NaN or infinity",
            ));
        }
        if !(params.peak_luminance.is_finite() && params.peak_luminance > 0.0) {
            return Err(PipelineError::value(
                "display.peak_luminance",
                format!("{}; expected a positive cd/m^2", params.peak_luminance),
            ));
        }
        if let Transfer::Gamma(g) = params.transfer {
            if !(g.is_finite() && g > 0.0) {
                return Err(PipelineError::value(
                    "display.gamma",
                    format!("{g}; expected a positive exponent"),
                ));
            }
        }
        let m_lms: [[f64; 3]; 3] =
            std::array::from_fn(|i| [params.m[i][0], params.m[i][1], params.m[i][2]]);
        let inv = invert3(&m_lms).ok_or_else(|| {
            PipelineError::value(
                "display.m",
                "the LMS columns of the display matrix are singular (dependent primaries)",
            )
        })?;
        let white: [f64; 3] = std::array::from_fn(|i| inv[i][0] + inv[i][1] + inv[i][2]);
        if white.iter().any(|&v| v <= 0.0) {
            return Err(PipelineError::value(
                "display.m",
                format!(
                    "the display white M_lms^-1 (1,1,1) = {white:?} has a non-positive cone \
                     response; expected a physical white"
                ),
            ));
        }
        let yw = lum(white);
        let y_rgb: [f64; 3] = std::array::from_fn(|j| (Y_L * inv[0][j] + Y_M * inv[1][j]) / yw);
        Ok(DisplayModel {
            m_lms,
            white,
            y_rgb,
            params,
        })
    }

    /// The display numbers this model was made from.
    pub fn params(&self) -> &DisplayParams {
        &self.params
    }

    /// The display white in LMS (`M_lms^-1 (1, 1, 1)`).
    pub fn white_lms(&self) -> [f64; 3] {
        self.white
    }

    /// The luminance weights of display-white RGB in f32 (for the gamut mapping): `Y =
    /// w . rgb`, `w . (1, 1, 1) = 1`.
    pub fn luminance_row(&self) -> [f32; 3] {
        self.y_rgb.map(|v| v as f32)
    }

    /// Luminance of a display-white RGB vector (see the module docs).
    pub fn rgb_luminance(&self, c: [f64; 3]) -> f64 {
        self.y_rgb[0] * c[0] + self.y_rgb[1] * c[1] + self.y_rgb[2] * c[2]
    }

    /// Von Kries gains taking the adopted white `adopted` (LMS, any positive scale) to the
    /// display white with degree `degree` relative to the reference white. `None` when the
    /// adopted white is not a positive finite LMS (e.g. grey world on a black frame).
    pub fn gains(&self, adopted: [f64; 3], degree: f64) -> Option<[f64; 3]> {
        if adopted.iter().any(|v| !(v.is_finite() && *v > 0.0)) {
            return None;
        }
        // diag(g) e = w Y(e): the adopted white of any luminance becomes the display white
        // of the same luminance, i.e. RGB (Y(e), Y(e), Y(e)) after M_lms.
        let ya = lum(adopted);
        let yr = lum(D65_LMS);
        let full: [f64; 3] = std::array::from_fn(|i| self.white[i] * ya / adopted[i]);
        let reference: [f64; 3] = std::array::from_fn(|i| self.white[i] * yr / D65_LMS[i]);
        Some(std::array::from_fn(|i| {
            degree * full[i] + (1.0 - degree) * reference[i]
        }))
    }

    /// Gains of the reference white D65 (those of the rod term).
    pub fn reference_gains(&self) -> [f64; 3] {
        self.gains(D65_LMS, 1.0).expect("D65 is a positive LMS")
    }

    /// The pixel matrix `M_lms diag(gains)` (LMS -> display-white RGB) and its luminance row.
    pub fn pixel_matrix(&self, gains: [f64; 3]) -> PixelMatrix {
        let m: [[f64; 3]; 3] =
            std::array::from_fn(|i| std::array::from_fn(|j| self.m_lms[i][j] * gains[j]));
        let y: [f64; 3] = std::array::from_fn(|j| (0..3).map(|i| self.y_rgb[i] * m[i][j]).sum());
        PixelMatrix {
            m: m.map(|r| r.map(|v| v as f32)),
            y: y.map(|v| v as f32),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> DisplayModel {
        DisplayModel::new(DisplayParams::default()).unwrap()
    }

    #[test]
    fn d65_maps_to_display_white_and_keeps_its_luminance() {
        let d = model();
        let pm = d.pixel_matrix(d.reference_gains());
        // 1 cd/m^2 of D65 -> RGB (1, 1, 1), luminance 1.
        let rgb = pm.apply(D65_LMS.map(|v| v as f32));
        for c in rgb {
            assert!((c - 1.0).abs() < 1e-5, "{rgb:?}");
        }
        assert!((pm.luminance(D65_LMS.map(|v| v as f32)) - 1.0).abs() < 1e-5);
        // The luminance row reproduces Y for any LMS under the reference gains: the display
        // shows the same luminance the scene had (von Kries by D65 keeps Y of D65 only, but
        // the paper's M_lms with reference gains is a fixed linear map: check one more colour
        // by hand through the inverse).
        assert!((d.rgb_luminance([1.0, 1.0, 1.0]) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn the_paper_matrix_alone_renders_d65_green() {
        // Why the white balance toward the display white exists (module docs): M_lms D65.
        let p = DisplayParams::default();
        let rgb: Vec<f64> = (0..3)
            .map(|i| (0..3).map(|j| p.m[i][j] * D65_LMS[j]).sum())
            .collect();
        // R = 0.65216 * 1.011937 - 0.75068 * 0.866617 - 0.03467 * 0.555807
        //   = 0.659945 - 0.650548 - 0.019270 = -0.009873
        assert!((rgb[0] - -0.009873).abs() < 1e-5, "{rgb:?}");
        assert!(rgb[1] > 3.0 * rgb[2].abs() && rgb[1] > 0.25);
    }

    #[test]
    fn a_fixed_white_maps_to_display_white_and_degree_blends() {
        let d = model();
        // Illuminant A-like white: much more L than S.
        let a_white = [1.2, 0.9, 0.2];
        let g = d.gains(a_white, 1.0).unwrap();
        let pm = d.pixel_matrix(g);
        let rgb = pm.apply(a_white.map(|v| v as f32));
        let y = Y_L * a_white[0] + Y_M * a_white[1];
        for c in rgb {
            assert!((f64::from(c) / y - 1.0).abs() < 1e-5, "{rgb:?}");
        }
        let half = d.gains(a_white, 0.5).unwrap();
        let r = d.reference_gains();
        for i in 0..3 {
            assert!((half[i] - 0.5 * (g[i] + r[i])).abs() < 1e-12);
        }
        assert!(d.gains([0.0, 1.0, 1.0], 1.0).is_none());
    }

    #[test]
    fn srgb_known_values_and_round_trip() {
        let t = Transfer::Srgb;
        assert_eq!(t.encode(0.0), 0.0);
        assert!((t.encode(1.0) - 1.0).abs() < 1e-12);
        // 0.18 linear -> 0.4614 (1.055 * 0.18^(1/2.4) - 0.055).
        assert!((t.encode(0.18) - 0.461_356).abs() < 1e-5);
        assert!((t.encode(0.002) - 0.025_84).abs() < 1e-6);
        for i in 0..=100 {
            let v = i as f64 / 100.0;
            for t in [Transfer::Srgb, Transfer::Gamma(2.2), Transfer::Linear] {
                assert!((t.decode(t.encode(v)) - v).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn bad_display_numbers_are_errors() {
        let mut p = DisplayParams::default();
        p.m[1][1] = f64::NAN;
        assert!(DisplayModel::new(p).is_err());
        let p = DisplayParams {
            m: [
                [1.0, 2.0, 3.0, 0.0],
                [2.0, 4.0, 6.0, 0.0],
                [0.0, 0.0, 1.0, 0.0],
            ],
            ..DisplayParams::default()
        };
        let e = DisplayModel::new(p).unwrap_err().to_string();
        assert!(e.contains("singular"), "{e}");
        let p = DisplayParams {
            peak_luminance: 0.0,
            ..DisplayParams::default()
        };
        assert!(DisplayModel::new(p).is_err());
        let p = DisplayParams {
            transfer: Transfer::Gamma(-1.0),
            ..DisplayParams::default()
        };
        assert!(DisplayModel::new(p).is_err());
    }
}
