//! The spectral fits of the paper and their check: the RGBP -> LMSR matrix `A = r_e pinv(r_s)`
//! (Eq. 7), the display matrix M (Eq. 9, as the least-squares inverse of the display -> LMSR
//! map, model.md section 4), the Luther-Ives residual of an `A` on the ColorChecker under
//! several illuminants (model.md section 3), and the absolute scale from a photometer reading.

use crate::error::CalibrationError;
use crate::linalg::{invert, matvec, LinalgError};
use crate::spectra::{integrate, planck_radiance, product, Curve, Spectra};

/// Largest accepted 1-norm condition number of the Gram matrix `r_s r_s^T` (or `D^T D`): the
/// Gram matrix squares the curves' condition, so this allows curves conditioned to 1e6, far
/// beyond any real sensor (a few hundred) yet well before f64 loses the fit (1e16).
pub const MAX_GRAM_CONDITION: f64 = 1e12;

/// `G = x x^T` for a set of curves (`G[i][j] = sum_lambda x_i x_j`).
fn gram<const N: usize>(x: &[Curve; N]) -> [[f64; N]; N] {
    let mut g = [[0.0; N]; N];
    for i in 0..N {
        for j in 0..N {
            g[i][j] = integrate(&x[i], &x[j]);
        }
    }
    g
}

fn check_curves(what: &'static str, name: &str, curves: &[Curve]) -> Result<(), CalibrationError> {
    for (c, curve) in curves.iter().enumerate() {
        if let Some(i) = curve.iter().position(|v| !v.is_finite()) {
            return Err(CalibrationError::fit(
                what,
                format!("{name} curve {c} is not finite at {} nm", 400 + i),
            ));
        }
    }
    Ok(())
}

fn inverse_checked<const N: usize>(
    what: &'static str,
    name: &str,
    g: &[[f64; N]; N],
) -> Result<[[f64; N]; N], CalibrationError> {
    match invert(g) {
        Ok((inv, cond)) if cond <= MAX_GRAM_CONDITION => Ok(inv),
        Ok((_, cond)) => Err(CalibrationError::fit(
            what,
            format!(
                "the {name} curves are nearly linearly dependent (Gram condition {cond:.3e} > \
                 {MAX_GRAM_CONDITION:.0e}); the fit would amplify noise"
            ),
        )),
        Err(LinalgError::Singular { column }) => Err(CalibrationError::fit(
            what,
            format!("the {name} curves are linearly dependent (singular at channel {column})"),
        )),
        Err(LinalgError::NotFinite) => Err(CalibrationError::fit(
            what,
            format!("the {name} curves are not finite"),
        )),
    }
}

/// The RGBP -> LMSR matrix of Eq. 7, `A = r_e pinv(r_s)`, with `r_s` the sensor's R, G, B, P
/// curves and `r_e` the eye's L, M, S, R curves (rows), sampled at 1 nm over 400..=700 nm.
///
/// `pinv(r_s) = r_s^T (r_s r_s^T)^-1` (r_s has full row rank), so `A = (r_e r_s^T)
/// (r_s r_s^T)^-1`: the least-squares map that takes each sensor curve combination to the eye
/// curves. Errors when the sensor curves are linearly dependent or badly conditioned.
pub fn fit_rgbp_to_lmsr(
    sensor: &[Curve; 4],
    eye: &[Curve; 4],
) -> Result<[[f64; 4]; 4], CalibrationError> {
    const WHAT: &str = "fit_rgbp_to_lmsr";
    check_curves(WHAT, "sensor", sensor)?;
    check_curves(WHAT, "eye", eye)?;
    let g_inv = inverse_checked(WHAT, "sensor", &gram(sensor))?;
    let mut cross = [[0.0; 4]; 4];
    for (e, row) in cross.iter_mut().enumerate() {
        for (s, v) in row.iter_mut().enumerate() {
            *v = integrate(&eye[e], &sensor[s]);
        }
    }
    Ok(crate::linalg::matmul(&cross, &g_inv))
}

/// The display's 4 x 3 map from linear drive (R, G, B) to LMSR: `D[j][i] = sum_lambda
/// r_j(lambda) d_i(lambda)`, the m_ij of Eq. 9 (transposed to act on RGB column vectors).
pub fn display_to_lmsr(display: &[Curve; 3], eye: &[Curve; 4]) -> [[f64; 3]; 4] {
    let mut d = [[0.0; 3]; 4];
    for (j, row) in d.iter_mut().enumerate() {
        for (i, v) in row.iter_mut().enumerate() {
            *v = integrate(&eye[j], &display[i]);
        }
    }
    d
}

/// The 3 x 4 matrix M (LMSR -> display RGB) of Eq. 9, as model.md section 4 reads it: the
/// least-squares inverse `M = (D^T D)^-1 D^T` of the display -> LMSR map D
/// ([`display_to_lmsr`]). `display` holds the emission of each primary at full drive (e.g.
/// W sr^-1 m^-2 nm^-1); M then maps model-unit LMSR to linear drive, `M D = I`.
pub fn fit_display_matrix(
    display: &[Curve; 3],
    eye: &[Curve; 4],
) -> Result<[[f64; 4]; 3], CalibrationError> {
    const WHAT: &str = "fit_display_matrix";
    check_curves(WHAT, "display", display)?;
    check_curves(WHAT, "eye", eye)?;
    let d = display_to_lmsr(display, eye);
    let dt = crate::linalg::transpose(&d);
    let dtd = crate::linalg::matmul(&dt, &d);
    let inv = inverse_checked(WHAT, "display", &dtd)?;
    Ok(crate::linalg::matmul(&inv, &dt))
}

/// The relative LMSR error of one patch under one illuminant.
#[derive(Debug, Clone, PartialEq)]
pub struct PatchResidual {
    /// The illuminant's name.
    pub illuminant: String,
    /// The patch's name.
    pub patch: String,
    /// `|A b_s - b_e| / |b_e|` (Euclidean norms over L, M, S, R in model units).
    pub relative_error: f64,
    /// Per channel `(A b_s - b_e)_c / (b_e)_c` (L, M, S, R); can be large where `b_e,c` is small.
    pub channel_errors: [f64; 4],
}

/// The Luther-Ives residual of an `A`: how far the sensor is from a linear transform of the eye.
#[derive(Debug, Clone, PartialEq)]
pub struct LutherIvesReport {
    /// One entry per (illuminant, patch), illuminants outermost.
    pub patches: Vec<PatchResidual>,
    /// Median of `relative_error` over all entries.
    pub median: f64,
    /// Largest `relative_error`.
    pub max: f64,
    /// The entry with the largest error.
    pub worst: String,
}

/// The reference illuminants of model.md section 3: D65, A and a 4100 K Planckian (relative
/// power: the residual is scale-free).
pub fn reference_illuminants() -> Vec<(String, Curve)> {
    let s = Spectra::builtin();
    vec![
        ("D65".to_string(), s.d65),
        ("A".to_string(), s.illuminant_a),
        (
            "Planck 4100 K".to_string(),
            planck_radiance(4100.0).expect("4100 K is a valid temperature"),
        ),
    ]
}

/// The Luther-Ives residual of `a` for a sensor (`sensor`: R, G, B, P curves) against the eye
/// (`eye`: L, M, S, R curves in any consistent units) over `reflectances` lit by each of
/// `illuminants`: per patch `b_s = r_s (rho * E)`, `b_e = r_e (rho * E)`, error
/// `|A b_s - b_e| / |b_e|`; reports median and max. Errors for empty inputs or a patch the
/// eye does not see (`b_e = 0`).
pub fn luther_ives_residual(
    a: &[[f64; 4]; 4],
    sensor: &[Curve; 4],
    eye: &[Curve; 4],
    reflectances: &[(String, Curve)],
    illuminants: &[(String, Curve)],
) -> Result<LutherIvesReport, CalibrationError> {
    const WHAT: &str = "luther_ives_residual";
    if reflectances.is_empty() || illuminants.is_empty() {
        return Err(CalibrationError::fit(
            WHAT,
            "needs at least one reflectance and one illuminant",
        ));
    }
    let mut patches = Vec::with_capacity(reflectances.len() * illuminants.len());
    for (ill_name, ill) in illuminants {
        for (patch_name, rho) in reflectances {
            let radiance = product(rho, ill);
            let bs: [f64; 4] = std::array::from_fn(|c| integrate(&sensor[c], &radiance));
            let be: [f64; 4] = std::array::from_fn(|c| integrate(&eye[c], &radiance));
            let est = matvec(a, &bs);
            let err: [f64; 4] = std::array::from_fn(|c| est[c] - be[c]);
            let norm = |v: &[f64; 4]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
            let be_norm = norm(&be);
            if !(be_norm > 0.0 && be_norm.is_finite()) {
                return Err(CalibrationError::fit(
                    WHAT,
                    format!("patch {patch_name} under {ill_name} gives no eye response"),
                ));
            }
            patches.push(PatchResidual {
                illuminant: ill_name.clone(),
                patch: patch_name.clone(),
                relative_error: norm(&err) / be_norm,
                channel_errors: std::array::from_fn(|c| err[c] / be[c]),
            });
        }
    }
    let median = median_of(patches.iter().map(|p| p.relative_error));
    let worst = patches
        .iter()
        .max_by(|x, y| x.relative_error.total_cmp(&y.relative_error))
        .expect("at least one patch");
    Ok(LutherIvesReport {
        median,
        max: worst.relative_error,
        worst: format!("{} under {}", worst.patch, worst.illuminant),
        patches,
    })
}

/// The median of some values (the mean of the middle two for an even count; 0 for none).
fn median_of(values: impl Iterator<Item = f64>) -> f64 {
    let mut sorted: Vec<f64> = values.collect();
    sorted.sort_by(f64::total_cmp);
    let n = sorted.len();
    match n {
        0 => 0.0,
        _ if n % 2 == 1 => sorted[n / 2],
        _ => 0.5 * (sorted[n / 2 - 1] + sorted[n / 2]),
    }
}

/// The residual under one illuminant of a [`LutherIvesReport`].
#[derive(Debug, Clone, PartialEq)]
pub struct IlluminantResidual {
    /// The illuminant's name.
    pub illuminant: String,
    /// Median of `relative_error` over the patches under it.
    pub median: f64,
    /// Largest `relative_error` under it.
    pub max: f64,
}

impl LutherIvesReport {
    /// The residual per illuminant, in the order the illuminants were given: e.g. the D65
    /// median is what an end-to-end test of a chart under D65 measures.
    pub fn by_illuminant(&self) -> Vec<IlluminantResidual> {
        let mut names: Vec<&str> = Vec::new();
        for p in &self.patches {
            if !names.contains(&p.illuminant.as_str()) {
                names.push(&p.illuminant);
            }
        }
        names
            .into_iter()
            .map(|name| {
                let errors = || {
                    self.patches
                        .iter()
                        .filter(move |p| p.illuminant == name)
                        .map(|p| p.relative_error)
                };
                IlluminantResidual {
                    illuminant: name.to_string(),
                    median: median_of(errors()),
                    max: errors().fold(0.0, f64::max),
                }
            })
            .collect()
    }
}

/// The absolute scale factor (model.md section 2): a patch of known luminance `known_cd_m2`
/// (photometer reading) measured as `measured_mean_luminance` in the current model units gives
/// `scale = known / measured`; multiply the calibration's `scale` by it. Both must be finite
/// and positive.
pub fn absolute_scale(
    measured_mean_luminance: f64,
    known_cd_m2: f64,
) -> Result<f64, CalibrationError> {
    const WHAT: &str = "absolute_scale";
    if !(known_cd_m2.is_finite() && known_cd_m2 > 0.0) {
        return Err(CalibrationError::fit(
            WHAT,
            format!("the known luminance must be a positive number of cd/m^2, got {known_cd_m2}"),
        ));
    }
    if !(measured_mean_luminance.is_finite() && measured_mean_luminance > 0.0) {
        return Err(CalibrationError::fit(
            WHAT,
            format!(
                "the measured luminance must be positive, got {measured_mean_luminance} (region \
                 black or saturated?)"
            ),
        ));
    }
    Ok(known_cd_m2 / measured_mean_luminance)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::linalg::matmul;

    #[test]
    fn residual_per_illuminant_splits_the_patches_and_medians_by_hand() {
        let patch = |ill: &str, e: f64| PatchResidual {
            illuminant: ill.to_string(),
            patch: format!("p{e}"),
            relative_error: e,
            channel_errors: [0.0; 4],
        };
        // D65: 0.1, 0.3, 0.2 -> median 0.2, max 0.3; A: 0.5, 0.4 -> median 0.45, max 0.5.
        let report = LutherIvesReport {
            patches: vec![
                patch("D65", 0.1),
                patch("D65", 0.3),
                patch("A", 0.5),
                patch("D65", 0.2),
                patch("A", 0.4),
            ],
            median: 0.3,
            max: 0.5,
            worst: String::new(),
        };
        let by = report.by_illuminant();
        assert_eq!(by.len(), 2);
        assert_eq!(
            (by[0].illuminant.as_str(), by[0].median, by[0].max),
            ("D65", 0.2, 0.3)
        );
        assert_eq!(
            (by[1].illuminant.as_str(), by[1].median, by[1].max),
            ("A", 0.45, 0.5)
        );
    }
    use crate::spectra::SAMPLES;

    fn eye() -> [Curve; 4] {
        Spectra::builtin().eye_curves_model_units()
    }

    /// Sensor curves that are an exact, invertible combination of the eye curves:
    /// r_s = B r_e, so Eq. 7 must give A = B^-1.
    #[test]
    fn a_recovers_an_exactly_representable_sensor() {
        let e = eye();
        let b = [
            [0.004, 0.001, 0.0, 0.0002],
            [0.001, 0.003, 0.0005, 0.0],
            [0.0, 0.0002, 0.002, 0.0003],
            [0.0007, 0.0006, 0.0004, 0.0009],
        ];
        let sensor: [Curve; 4] = std::array::from_fn(|s| {
            let mut c = [0.0; SAMPLES];
            for (i, v) in c.iter_mut().enumerate() {
                *v = (0..4).map(|k| b[s][k] * e[k][i]).sum();
            }
            c
        });
        let a = fit_rgbp_to_lmsr(&sensor, &e).unwrap();
        let (b_inv, _) = invert(&b).unwrap();
        for i in 0..4 {
            for j in 0..4 {
                let tol = 1e-9 * b_inv[i][j].abs().max(1.0);
                assert!(
                    (a[i][j] - b_inv[i][j]).abs() < tol,
                    "A[{i}][{j}] {} vs {}",
                    a[i][j],
                    b_inv[i][j]
                );
            }
        }
        // And the residual of an exact sensor is zero on every patch.
        let s = Spectra::builtin();
        let report =
            luther_ives_residual(&a, &sensor, &e, &s.colorchecker, &reference_illuminants())
                .unwrap();
        assert_eq!(report.patches.len(), 72);
        assert!(report.max < 1e-9, "max {}", report.max);
    }

    #[test]
    fn dependent_sensor_curves_are_an_error() {
        let e = eye();
        let sensor = [e[0], e[1], e[2], e[1]];
        let err = fit_rgbp_to_lmsr(&sensor, &e).unwrap_err().to_string();
        assert!(
            err.starts_with("fit_rgbp_to_lmsr: the sensor curves are"),
            "{err}"
        );
        let mut nearly = e;
        nearly[3] = e[1];
        nearly[3][100] += 1e-9;
        assert!(fit_rgbp_to_lmsr(&nearly, &e).is_err());
        let mut nan = e;
        nan[2][5] = f64::NAN;
        let err = fit_rgbp_to_lmsr(&nan, &e).unwrap_err().to_string();
        assert!(err.contains("not finite at 405 nm"), "{err}");
    }

    #[test]
    #[allow(clippy::needless_range_loop)] // indices read as the matrix formulas
    fn display_matrix_is_the_least_squares_inverse() {
        let e = eye();
        // Three smooth primaries (Gaussian bumps) at plausible LCD positions.
        let bump = |centre: f64, width: f64, peak: f64| -> Curve {
            std::array::from_fn(|i| {
                let x = (400.0 + i as f64 - centre) / width;
                peak * (-0.5 * x * x).exp()
            })
        };
        let display = [
            bump(610.0, 20.0, 0.004),
            bump(545.0, 25.0, 0.003),
            bump(455.0, 15.0, 0.005),
        ];
        let m = fit_display_matrix(&display, &e).unwrap();
        let d = display_to_lmsr(&display, &e);
        // M D = I (left inverse).
        let md = matmul(&m, &d);
        for (i, row) in md.iter().enumerate() {
            for (j, v) in row.iter().enumerate() {
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((v - want).abs() < 1e-10, "MD[{i}][{j}] = {v}");
            }
        }
        // Least squares: the residual x - D M x is orthogonal to D's columns for any x.
        let x = [120.0, 80.0, 10.0, 200.0];
        let dmx = matvec(&d, &matvec(&m, &x));
        for i in 0..3 {
            let dot: f64 = (0..4).map(|j| d[j][i] * (x[j] - dmx[j])).sum();
            assert!(dot.abs() < 1e-9 * 200.0 * 100.0, "column {i}: {dot}");
        }
        // A white of equal drive maps back to equal drive.
        let white: [f64; 4] = std::array::from_fn(|j| d[j].iter().sum());
        let rgb = matvec(&m, &white);
        assert!(rgb.iter().all(|v| (v - 1.0).abs() < 1e-10), "{rgb:?}");
        assert!(fit_display_matrix(&[display[0], display[0], display[2]], &e).is_err());
    }

    #[test]
    fn absolute_scale_is_known_over_measured() {
        assert_eq!(absolute_scale(4.0, 100.0).unwrap(), 25.0);
        assert!(absolute_scale(0.0, 100.0)
            .unwrap_err()
            .to_string()
            .contains("measured"));
        assert!(absolute_scale(1.0, -3.0)
            .unwrap_err()
            .to_string()
            .contains("known"));
        assert!(absolute_scale(f64::NAN, 3.0).is_err());
    }
}
