//! Spectral data: curves sampled at 1 nm from 400 to 700 nm (the paper's Eq. 3-4 range), the
//! spectral CSV loader (`cli.md`, "Spectral CSV"), the built-in tables (cone fundamentals,
//! V'(lambda), V(lambda), D65, A, the 24 ColorChecker reflectances; see
//! `data/spectra/README.md` for their sources), Planck's law, and the conversion of the eye
//! curves to the model's units (`design/model.md` section 0).

use crate::error::CalibrationError;
use std::sync::OnceLock;

/// First sampled wavelength, nm (the paper's sums run over 400..=700 nm).
pub const WAVELENGTH_MIN_NM: usize = 400;
/// Last sampled wavelength, nm.
pub const WAVELENGTH_MAX_NM: usize = 700;
/// Number of 1 nm samples in 400..=700 nm.
pub const SAMPLES: usize = WAVELENGTH_MAX_NM - WAVELENGTH_MIN_NM + 1;

/// One spectral curve: `curve[i]` is the value at `400 + i` nm.
pub type Curve = [f64; SAMPLES];

/// Maximum luminous efficacy of photopic vision, lm/W (CIE): L, M, S are the cone
/// fundamentals times this, so `Y = 0.689903 L + 0.348322 M` is in cd/m^2 (model.md 0).
pub const K_PHOTOPIC_LM_PER_W: f64 = 683.0;
/// Scotopic luminous efficacy, lm/W (CIE 1951, 1700 lm/W at 507 nm): R = this times V'.
pub const K_SCOTOPIC_LM_PER_W: f64 = 1700.0;
/// Weight of L in the CIE 2006 luminous efficiency function V = 0.689903 l + 0.348322 m.
pub const Y_FROM_L: f64 = 0.689903;
/// Weight of M in the CIE 2006 luminous efficiency function.
pub const Y_FROM_M: f64 = 0.348322;

/// The wavelength of sample `i`, nm.
pub fn wavelength_nm(i: usize) -> f64 {
    (WAVELENGTH_MIN_NM + i) as f64
}

/// `sum_lambda a(lambda) b(lambda) * 1 nm`: the discretised integral of Eq. 3-4.
pub fn integrate(a: &Curve, b: &Curve) -> f64 {
    a.iter().zip(b.iter()).map(|(x, y)| x * y).sum()
}

/// The sample-wise product of two curves (e.g. reflectance times illuminant).
pub fn product(a: &Curve, b: &Curve) -> Curve {
    let mut out = [0.0; SAMPLES];
    for i in 0..SAMPLES {
        out[i] = a[i] * b[i];
    }
    out
}

/// A curve multiplied by a constant.
pub fn scaled(a: &Curve, k: f64) -> Curve {
    let mut out = *a;
    out.iter_mut().for_each(|v| *v *= k);
    out
}

/// Planck constant, J s (CODATA 2018, exact).
const PLANCK_H: f64 = 6.626_070_15e-34;
/// Speed of light in vacuum, m/s (exact).
const LIGHT_C: f64 = 299_792_458.0;
/// Boltzmann constant, J/K (CODATA 2018, exact).
const BOLTZMANN_K: f64 = 1.380_649e-23;

/// Spectral radiance of a black body at `temperature_k`, W sr^-1 m^-2 nm^-1, at one
/// wavelength (Planck's law, in vacuum).
pub fn planck_radiance_at(wavelength_nm: f64, temperature_k: f64) -> f64 {
    let l = wavelength_nm * 1e-9;
    let c1 = 2.0 * PLANCK_H * LIGHT_C * LIGHT_C;
    let c2 = PLANCK_H * LIGHT_C / BOLTZMANN_K;
    // Per metre of wavelength, then per nanometre.
    c1 / l.powi(5) / (c2 / (l * temperature_k)).exp_m1() * 1e-9
}

/// Planck's law sampled at 1 nm over 400..=700 nm, W sr^-1 m^-2 nm^-1. Errors for a
/// temperature that is not finite and positive.
pub fn planck_radiance(temperature_k: f64) -> Result<Curve, CalibrationError> {
    if !(temperature_k.is_finite() && temperature_k > 0.0) {
        return Err(CalibrationError::fit(
            "planck_radiance",
            format!("temperature must be a positive number of kelvin, got {temperature_k}"),
        ));
    }
    let mut out = [0.0; SAMPLES];
    for (i, v) in out.iter_mut().enumerate() {
        *v = planck_radiance_at(wavelength_nm(i), temperature_k);
    }
    Ok(out)
}

/// A spectral table read from CSV, resampled to 1 nm over 400..=700 nm.
#[derive(Debug, Clone, PartialEq)]
pub struct SpectralTable {
    /// Column names, in file order (without `wavelength_nm`).
    pub names: Vec<String>,
    /// One curve per column.
    pub curves: Vec<Curve>,
}

/// Two wavelength steps are "the same" within this fraction of the step: decimal wavelengths
/// such as 0.1 nm steps are not exact in binary, a real irregularity is far larger.
const STEP_TOLERANCE: f64 = 1e-6;

impl SpectralTable {
    /// Reads a spectral CSV file (see [`SpectralTable::from_csv_str`]).
    pub fn load(path: impl AsRef<std::path::Path>) -> Result<SpectralTable, CalibrationError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|e| CalibrationError::Io {
            path: path.display().to_string(),
            detail: e.to_string(),
        })?;
        Self::from_csv_str(&text, &path.display().to_string())
    }

    /// Parses a spectral CSV: lines starting with `#` and blank lines are skipped; the first
    /// other line is the header, first column `wavelength_nm`, then one named column per
    /// channel; then one row per wavelength, increasing, at any regular step, covering
    /// 400..=700 nm. Values are linearly interpolated to 1 nm. `origin` names the file in
    /// errors.
    pub fn from_csv_str(text: &str, origin: &str) -> Result<SpectralTable, CalibrationError> {
        let mut lines = text
            .lines()
            .enumerate()
            .map(|(i, l)| (i + 1, l.trim()))
            .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'));
        let (header_line, header) = lines
            .next()
            .ok_or_else(|| CalibrationError::csv(origin, None, None, "no header row"))?;
        let cols: Vec<&str> = header.split(',').map(str::trim).collect();
        if cols[0] != "wavelength_nm" {
            return Err(CalibrationError::csv(
                origin,
                Some(header_line),
                None,
                format!(
                    "the first column must be named wavelength_nm, found {:?}",
                    cols[0]
                ),
            ));
        }
        let names: Vec<String> = cols[1..].iter().map(|s| s.to_string()).collect();
        if names.is_empty() {
            return Err(CalibrationError::csv(
                origin,
                Some(header_line),
                None,
                "no channel columns after wavelength_nm",
            ));
        }
        for (i, n) in names.iter().enumerate() {
            if n.is_empty() {
                return Err(CalibrationError::csv(
                    origin,
                    Some(header_line),
                    None,
                    format!("column {} has an empty name", i + 2),
                ));
            }
            if names[..i].iter().any(|m| m.eq_ignore_ascii_case(n)) {
                return Err(CalibrationError::csv(
                    origin,
                    Some(header_line),
                    Some(n),
                    "column name appears twice",
                ));
            }
        }
        let mut wl: Vec<f64> = Vec::new();
        let mut wl_lines: Vec<usize> = Vec::new();
        let mut values: Vec<Vec<f64>> = vec![Vec::new(); names.len()];
        for (line_no, line) in lines {
            let cells: Vec<&str> = line.split(',').map(str::trim).collect();
            if cells.len() != cols.len() {
                return Err(CalibrationError::csv(
                    origin,
                    Some(line_no),
                    None,
                    format!(
                        "{} cells, the header has {} columns",
                        cells.len(),
                        cols.len()
                    ),
                ));
            }
            for (c, cell) in cells.iter().enumerate() {
                let name = if c == 0 {
                    "wavelength_nm"
                } else {
                    &names[c - 1]
                };
                let v: f64 = cell.parse().map_err(|_| {
                    CalibrationError::csv(
                        origin,
                        Some(line_no),
                        Some(name),
                        format!("{cell:?} is not a number"),
                    )
                })?;
                if !v.is_finite() {
                    return Err(CalibrationError::csv(
                        origin,
                        Some(line_no),
                        Some(name),
                        format!("{cell:?} is not a finite number"),
                    ));
                }
                if c == 0 {
                    wl.push(v);
                    wl_lines.push(line_no);
                } else {
                    values[c - 1].push(v);
                }
            }
        }
        if wl.len() < 2 {
            return Err(CalibrationError::csv(
                origin,
                None,
                Some("wavelength_nm"),
                format!(
                    "{} data rows; need a regular series covering 400-700 nm",
                    wl.len()
                ),
            ));
        }
        let step = wl[1] - wl[0];
        if step <= 0.0 {
            return Err(CalibrationError::csv(
                origin,
                Some(wl_lines[1]),
                Some("wavelength_nm"),
                format!("wavelengths must increase: {} after {}", wl[1], wl[0]),
            ));
        }
        for i in 2..wl.len() {
            let d = wl[i] - wl[i - 1];
            if (d - step).abs() > STEP_TOLERANCE * step {
                return Err(CalibrationError::csv(
                    origin,
                    Some(wl_lines[i]),
                    Some("wavelength_nm"),
                    format!(
                        "irregular step: {} nm after {} nm is a step of {d} nm, the table \
                         started with steps of {step} nm (missing or extra wavelength?)",
                        wl[i],
                        wl[i - 1]
                    ),
                ));
            }
        }
        let (first, last) = (wl[0], wl[wl.len() - 1]);
        let tol = STEP_TOLERANCE * step;
        if first > WAVELENGTH_MIN_NM as f64 + tol || last < WAVELENGTH_MAX_NM as f64 - tol {
            return Err(CalibrationError::csv(
                origin,
                None,
                Some("wavelength_nm"),
                format!(
                    "covers {first}-{last} nm; the table must cover {WAVELENGTH_MIN_NM}-\
                     {WAVELENGTH_MAX_NM} nm"
                ),
            ));
        }
        let curves = values.iter().map(|v| resample(first, step, v)).collect();
        Ok(SpectralTable { names, curves })
    }

    /// The curve of the column named `name` (ASCII case-insensitive).
    pub fn curve(&self, name: &str) -> Option<&Curve> {
        self.names
            .iter()
            .position(|n| n.eq_ignore_ascii_case(name))
            .map(|i| &self.curves[i])
    }

    /// The curves of exactly the columns `expected`, in that order (file order does not
    /// matter; names compare ASCII case-insensitively). Errors name the missing and the
    /// unexpected columns. `origin` names the file in errors.
    pub fn columns<const N: usize>(
        &self,
        expected: [&str; N],
        origin: &str,
    ) -> Result<[Curve; N], CalibrationError> {
        let missing: Vec<&str> = expected
            .iter()
            .copied()
            .filter(|e| self.curve(e).is_none())
            .collect();
        let extra: Vec<&str> = self
            .names
            .iter()
            .map(String::as_str)
            .filter(|n| !expected.iter().any(|e| e.eq_ignore_ascii_case(n)))
            .collect();
        if !missing.is_empty() || !extra.is_empty() {
            let mut detail = format!(
                "columns are wavelength_nm,{}; expected wavelength_nm,{}",
                self.names.join(","),
                expected.join(",")
            );
            if !missing.is_empty() {
                detail += &format!(" (missing {})", missing.join(", "));
            }
            if !extra.is_empty() {
                detail += &format!(" (unexpected {})", extra.join(", "));
            }
            return Err(CalibrationError::csv(origin, None, None, detail));
        }
        let mut out = [[0.0; SAMPLES]; N];
        for (o, e) in out.iter_mut().zip(expected.iter()) {
            *o = *self.curve(e).expect("checked above");
        }
        Ok(out)
    }
}

/// Linear interpolation of a regular series starting at `first` with `step` to 1 nm.
fn resample(first: f64, step: f64, v: &[f64]) -> Curve {
    let mut out = [0.0; SAMPLES];
    for (i, o) in out.iter_mut().enumerate() {
        let pos = ((wavelength_nm(i) - first) / step).max(0.0);
        let k = (pos.floor() as usize).min(v.len() - 1);
        let t = pos - k as f64;
        *o = if k + 1 < v.len() {
            v[k] * (1.0 - t) + v[k + 1] * t
        } else {
            v[k]
        };
    }
    out
}

/// Number of patches of the ColorChecker Classic.
pub const COLORCHECKER_PATCHES: usize = 24;

/// The built-in spectral tables, parsed once from the CSVs embedded in the crate.
#[derive(Debug, Clone)]
pub struct Spectra {
    /// Stockman & Sharpe 2-degree cone fundamentals l, m, s (energy, peak 1).
    pub cones: [Curve; 3],
    /// CIE 1951 scotopic V'(lambda), peak 1.
    pub v_scotopic: Curve,
    /// CIE 1924 photopic V(lambda), peak 1.
    pub v_photopic: Curve,
    /// CIE D65, relative (100 at 560 nm).
    pub d65: Curve,
    /// CIE illuminant A, relative (100 at 560 nm).
    pub illuminant_a: Curve,
    /// The 24 ColorChecker Classic reflectances (N. Ohta), in chart order.
    pub colorchecker: [(String, Curve); COLORCHECKER_PATCHES],
}

const CONES_CSV: &str = include_str!("../data/spectra/cones_ss2.csv");
const V_SCOTOPIC_CSV: &str = include_str!("../data/spectra/scotopic_v_prime.csv");
const V_PHOTOPIC_CSV: &str = include_str!("../data/spectra/photopic_v_1924.csv");
const D65_CSV: &str = include_str!("../data/spectra/illuminant_d65.csv");
const A_CSV: &str = include_str!("../data/spectra/illuminant_a.csv");
const COLORCHECKER_CSV: &str = include_str!("../data/spectra/colorchecker_ohta.csv");

impl Spectra {
    /// The built-in tables (parsed on first use). The embedded files are checked by this
    /// crate's tests, so parsing them cannot fail at run time.
    pub fn builtin() -> &'static Spectra {
        static BUILTIN: OnceLock<Spectra> = OnceLock::new();
        BUILTIN.get_or_init(|| Self::parse_builtin().expect("embedded spectral tables are valid"))
    }

    fn parse_builtin() -> Result<Spectra, CalibrationError> {
        let one = |text: &str, origin: &str, col: &str| -> Result<Curve, CalibrationError> {
            let [c] = SpectralTable::from_csv_str(text, origin)?.columns([col], origin)?;
            Ok(c)
        };
        let cones = SpectralTable::from_csv_str(CONES_CSV, "cones_ss2.csv")?
            .columns(["L", "M", "S"], "cones_ss2.csv")?;
        let cc = SpectralTable::from_csv_str(COLORCHECKER_CSV, "colorchecker_ohta.csv")?;
        if cc.names.len() != COLORCHECKER_PATCHES {
            return Err(CalibrationError::csv(
                "colorchecker_ohta.csv",
                None,
                None,
                format!(
                    "{} patches, expected {COLORCHECKER_PATCHES}",
                    cc.names.len()
                ),
            ));
        }
        let colorchecker = std::array::from_fn(|i| (cc.names[i].clone(), cc.curves[i]));
        Ok(Spectra {
            cones,
            v_scotopic: one(V_SCOTOPIC_CSV, "scotopic_v_prime.csv", "V_prime")?,
            v_photopic: one(V_PHOTOPIC_CSV, "photopic_v_1924.csv", "V")?,
            d65: one(D65_CSV, "illuminant_d65.csv", "D65")?,
            illuminant_a: one(A_CSV, "illuminant_a.csv", "A")?,
            colorchecker,
        })
    }

    /// The eye's LMSR sensitivities in model units (model.md section 0): 683 lm/W times the
    /// cone fundamentals, and 1700 lm/W times V'. `integrate(curve, radiance)` with radiance in
    /// W sr^-1 m^-2 nm^-1 gives L, M, S (Y = 0.689903 L + 0.348322 M in cd/m^2) and R in
    /// scotopic cd/m^2.
    pub fn eye_curves_model_units(&self) -> [Curve; 4] {
        eye_curves_model_units(&self.cones, &self.v_scotopic)
    }
}

/// Converts normalised eye curves (cone fundamentals with peak 1, V' with peak 1) to model
/// units: L, M, S times 683 lm/W, R = V' times 1700 lm/W.
pub fn eye_curves_model_units(cones: &[Curve; 3], v_scotopic: &Curve) -> [Curve; 4] {
    [
        scaled(&cones[0], K_PHOTOPIC_LM_PER_W),
        scaled(&cones[1], K_PHOTOPIC_LM_PER_W),
        scaled(&cones[2], K_PHOTOPIC_LM_PER_W),
        scaled(v_scotopic, K_SCOTOPIC_LM_PER_W),
    ]
}

/// LMSR of a spectral radiance (W sr^-1 m^-2 nm^-1) in model units, with the built-in eye.
pub fn lmsr_of(radiance: &Curve) -> [f64; 4] {
    let eye = Spectra::builtin().eye_curves_model_units();
    std::array::from_fn(|c| integrate(&eye[c], radiance))
}

/// Photopic luminance `Y = 0.689903 L + 0.348322 M` (cd/m^2) of an LMSR vector in model units.
pub fn photopic_y(lmsr: &[f64; 4]) -> f64 {
    Y_FROM_L * lmsr[0] + Y_FROM_M * lmsr[1]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn peak(c: &Curve) -> (usize, f64) {
        c.iter().enumerate().fold(
            (0, f64::MIN),
            |b, (i, &v)| if v > b.1 { (i + 400, v) } else { b },
        )
    }

    #[test]
    fn builtin_tables_have_their_documented_peaks() {
        let s = Spectra::builtin();
        // Cone fundamentals: energy units, peak 1 (L near 570 nm, M near 545, S near 440).
        let (l_at, l) = peak(&s.cones[0]);
        let (m_at, m) = peak(&s.cones[1]);
        let (s_at, sv) = peak(&s.cones[2]);
        assert!(
            (l - 1.0).abs() < 1e-4 && (565..=572).contains(&l_at),
            "L {l} at {l_at}"
        );
        assert!(
            (m - 1.0).abs() < 1e-4 && (540..=546).contains(&m_at),
            "M {m} at {m_at}"
        );
        assert!(
            (sv - 1.0).abs() < 1e-4 && (438..=446).contains(&s_at),
            "S {sv} at {s_at}"
        );
        // V' is 1.000 (to the table's digits) at 506-508 nm.
        let (v_at, v) = peak(&s.v_scotopic);
        assert!(v == 1.0 && (505..=508).contains(&v_at), "V' {v} at {v_at}");
        assert!(s.v_scotopic[107] == 1.0 && s.v_scotopic[99] < 0.99);
        assert_eq!(peak(&s.v_photopic), (555, 1.0));
        assert_eq!(s.d65[160], 100.0);
        assert_eq!(s.illuminant_a[160], 100.0);
        assert_eq!(s.colorchecker[0].0, "dark_skin");
        assert_eq!(s.colorchecker[23].0, "black");
        for (name, r) in &s.colorchecker {
            assert!(r.iter().all(|&v| (0.0..=1.0).contains(&v)), "{name}");
        }
        // The white patch reflects far more than the black one everywhere.
        assert!((0..SAMPLES).all(|i| s.colorchecker[18].1[i] > 5.0 * s.colorchecker[23].1[i]));
    }

    #[test]
    fn cie_2006_luminance_weights_make_a_peak_one_v() {
        // V_2006 = 0.689903 l + 0.348322 m is normalised to peak 1 (at 555 nm): a check that the
        // cone table is the energy-unit, peak-1 Stockman & Sharpe set model.md assumes.
        let s = Spectra::builtin();
        let v: Vec<f64> = (0..SAMPLES)
            .map(|i| Y_FROM_L * s.cones[0][i] + Y_FROM_M * s.cones[1][i])
            .collect();
        let (at, max) = v.iter().enumerate().fold(
            (0, 0.0),
            |b, (i, &x)| if x > b.1 { (i + 400, x) } else { b },
        );
        assert!((max - 1.0).abs() < 2e-3, "peak {max} at {at}");
        assert!((553..=557).contains(&at), "peak at {at}");
    }

    #[test]
    fn planck_matches_reference_values() {
        // Reference values from an independent implementation (colour-science's planck_law given
        // the exact SI c1 = 2 pi h c^2 and c2 = h c / k), converted from per metre to per nanometre.
        let cases = [
            (555.0, 6500.0, 42_706.325_908_716),
            (450.0, 4100.0, 2_650.371_759_153_344),
            (400.0, 2856.0, 39.443_784_217_578_03),
            (700.0, 1000.0, 8.393_977_929_350_015e-4),
        ];
        for (wl, t, want) in cases {
            let got = planck_radiance_at(wl, t);
            assert!(
                (got / want - 1.0).abs() < 1e-6,
                "{wl} nm {t} K: {got} vs {want}"
            );
        }
        // Wien's displacement law: 5000 K peaks at 2.897771955e-3 / 5000 m = 579.55 nm.
        let c = planck_radiance(5000.0).unwrap();
        assert_eq!(peak(&c).0, 580);
        assert!(planck_radiance(0.0).is_err());
        assert!(planck_radiance(f64::NAN).is_err());
    }

    #[test]
    fn illuminant_a_is_planck_at_2848_k_with_the_old_c2() {
        // A is defined as Planck at 2848 K with c2 = 1.435e-2 m K; only c2 / T matters, so with
        // today's c2 = 1.438777e-2 it is a black body at 2848 * 1.438777 / 1.435 = 2855.5 K.
        let s = Spectra::builtin();
        let c2_now = PLANCK_H * LIGHT_C / BOLTZMANN_K;
        let t = 2848.0 * c2_now / 1.435e-2;
        let p = planck_radiance(t).unwrap();
        for i in 0..SAMPLES {
            let want = 100.0 * p[i] / p[160];
            assert!(
                (s.illuminant_a[i] / want - 1.0).abs() < 2e-4,
                "{} nm",
                wavelength_nm(i)
            );
        }
    }

    #[test]
    fn csv_resamples_a_5nm_table_linearly() {
        let mut text = String::from("# a comment\nwavelength_nm,X,Y\n");
        for wl in (395..=705).step_by(5) {
            text += &format!("{wl},{},{}\n", wl as f64 * 2.0, 1.0);
        }
        let t = SpectralTable::from_csv_str(&text, "t.csv").unwrap();
        let [y, x] = t.columns(["y", "X"], "t.csv").unwrap();
        for i in 0..SAMPLES {
            assert!((x[i] - 2.0 * wavelength_nm(i)).abs() < 1e-9);
            assert_eq!(y[i], 1.0);
        }
    }

    #[test]
    fn csv_errors_name_the_problem() {
        let mut good = String::from("wavelength_nm,R,G,B,P\n");
        for wl in (400..=700).step_by(10) {
            good += &format!("{wl},1,2,3,4\n");
        }
        assert!(SpectralTable::from_csv_str(&good, "s.csv").is_ok());

        // Range not covered: stops at 690 nm.
        let short: String = good
            .lines()
            .filter(|l| !l.starts_with("700"))
            .collect::<Vec<_>>()
            .join("\n");
        let e = SpectralTable::from_csv_str(&short, "s.csv")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("covers 400-690 nm") && e.contains("400-700"),
            "{e}"
        );

        // A missing row makes the step irregular; the error points at the line after the gap.
        let gap: String = good
            .lines()
            .filter(|l| !l.starts_with("550"))
            .collect::<Vec<_>>()
            .join("\n");
        let e = SpectralTable::from_csv_str(&gap, "s.csv")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("line 17") && e.contains("irregular step") && e.contains("560"),
            "{e}"
        );

        // Non-numeric cell: line and column named.
        let bad = good.replace("450,1,2,3,4", "450,1,two,3,4");
        let e = SpectralTable::from_csv_str(&bad, "s.csv")
            .unwrap_err()
            .to_string();
        assert_eq!(e, "s.csv: line 7, column \"G\": \"two\" is not a number");

        // Wrong column names for a sensor.
        let t = SpectralTable::from_csv_str(&good.replace(",P\n", ",W\n"), "s.csv").unwrap();
        let e = t
            .columns(["R", "G", "B", "P"], "s.csv")
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing P") && e.contains("unexpected W"), "{e}");

        // First column misnamed, short rows, decreasing wavelengths, empty file.
        let e = SpectralTable::from_csv_str(&good.replace("wavelength_nm", "nm"), "s.csv");
        assert!(e.unwrap_err().to_string().contains("wavelength_nm"));
        let e = SpectralTable::from_csv_str(&good.replace("450,1,2,3,4", "450,1,2"), "s.csv");
        assert!(e.unwrap_err().to_string().contains("3 cells"));
        let e = SpectralTable::from_csv_str("wavelength_nm,R\n700,1\n400,1\n", "s.csv");
        assert!(e.unwrap_err().to_string().contains("must increase"));
        assert!(SpectralTable::from_csv_str("# only a comment\n", "s.csv").is_err());
        let e = SpectralTable::from_csv_str(&good.replace("450,1,2,3,4", "450,1,nan,3,4"), "s.csv");
        assert!(e.unwrap_err().to_string().contains("not a finite number"));
    }
}
