//! A simulated RGBP sensor of this project's own design, for the virtual camera and for tests:
//! the Kodak TRUESENSE curves are not public, so this is a plausible stand-in built from
//! physical parts, each documented below:
//!
//! - silicon photodiode quantum efficiency of a front-illuminated interline CCD with
//!   microlenses (a broad hump, 0.55 at 540 nm, about 0.33 at 400 nm and 0.27 at 700 nm);
//! - an IR-cut (hot mirror) filter, 95% in the passband, 50% at 650 nm, a few % by 675 nm;
//! - dye colour filters: blue and green bandpasses (Gaussian, centres 455 and 535 nm), a red
//!   long-pass from 592 nm, each with a 2% floor (dyes never block completely); P has no
//!   colour filter, only 97% cover-glass transmission, as the paper describes.
//!
//! Quantum efficiency counts electrons per photon; the curves [`SimulatedSensor::curves`] are
//! its energy responsivity (times wavelength), normalised so that P peaks at 1. Electrons per
//! second follow from the scene radiance through the optics (f-number, lens transmittance,
//! pixel area); DN from the conversion gain; noise from shot noise, read noise and dark
//! current. The calibration of this sensor (A fitted with [`crate::fit::fit_rgbp_to_lmsr`],
//! linear response, absolute scale) is shipped as `data/simulated-rgbp.toml`.

use crate::error::CalibrationError;
use crate::fit::fit_rgbp_to_lmsr;
use crate::format::{Response, SensorCalibration};
use crate::spectra::{integrate, wavelength_nm, Curve, Spectra, SAMPLES};
use mesopic_pipeline::CfaTile;

/// Planck constant times the speed of light, J m: photons per joule at wavelength l are l/(hc).
const HC: f64 = 6.626_070_15e-34 * 299_792_458.0;

/// The camera optics in front of the sensor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Optics {
    /// Lens f-number N (image irradiance = pi T L / (4 N^2) for radiance L).
    pub f_number: f64,
    /// Lens transmittance T, 0..1.
    pub lens_transmittance: f64,
    /// Pixel pitch, micrometres (square pixels; fill factor is folded into the QE).
    pub pixel_pitch_um: f64,
}

impl Default for Optics {
    fn default() -> Self {
        Optics {
            // A fast machine-vision lens, the kind used for low-light work.
            f_number: 1.4,
            // A multi-coated lens loses about 10%.
            lens_transmittance: 0.9,
            // The pitch of Kodak's KAI interline CCDs of the TRUESENSE era.
            pixel_pitch_um: 5.5,
        }
    }
}

/// The simulated RGBP sensor: spectral curves, optics, and the electron/DN/noise model.
#[derive(Debug, Clone, PartialEq)]
pub struct SimulatedSensor {
    /// Energy responsivity of R, G, B, P at 1 nm (400..=700 nm), P's peak = 1.
    pub curves: [Curve; 4],
    /// Electrons per second per unit of `integrate(curve, radiance)`, radiance in
    /// W sr^-1 m^-2 nm^-1 (from the optics and the curves' normalisation).
    pub electrons_per_unit: f64,
    /// Optics used to derive `electrons_per_unit`.
    pub optics: Optics,
    /// The mosaic layout.
    pub cfa: CfaTile,
    /// Bits per sample.
    pub bit_depth: u32,
    /// Raw value of no light, DN.
    pub black_level: u16,
    /// Saturation, DN (the full well maps here at unit gain).
    pub white_level: u16,
    /// Full-well capacity, electrons.
    pub full_well_e: f64,
    /// Conversion gain at unit analog gain, electrons per DN.
    pub e_per_dn: f64,
    /// Read noise, electrons rms (before the analog gain).
    pub read_noise_e: f64,
    /// Dark current, electrons per second (not removed by the calibration: a virtual camera
    /// adds it, the merge sees it as a tiny offset).
    pub dark_current_e_per_s: f64,
}

/// Silicon QE of a front-illuminated interline CCD with microlenses: peak 0.55 at 540 nm,
/// falling to about 0.33 at 400 nm and 0.27 at 700 nm (a Gaussian hump of width 190 nm).
fn silicon_qe(l: f64) -> f64 {
    0.55 * (-((l - 540.0) / 190.0).powi(2)).exp()
}

/// IR-cut filter: 95% passband, logistic edge at 650 nm with a 7 nm slope (a few % by 675 nm).
fn ir_cut(l: f64) -> f64 {
    0.95 / (1.0 + ((l - 650.0) / 7.0).exp())
}

/// Dye filter leakage floor: no dye blocks completely.
const DYE_FLOOR: f64 = 0.02;

/// Colour filter transmittance for channel c (0..4 = R, G, B, P).
fn filter(c: usize, l: f64) -> f64 {
    match c {
        // Red long-pass, half transmission at 592 nm.
        0 => DYE_FLOOR + 0.90 / (1.0 + (-(l - 592.0) / 12.0).exp()),
        // Green bandpass centred at 535 nm.
        1 => DYE_FLOOR + 0.85 * (-((l - 535.0) / 42.0).powi(2)).exp(),
        // Blue bandpass centred at 455 nm.
        2 => DYE_FLOOR + 0.83 * (-((l - 455.0) / 38.0).powi(2)).exp(),
        // Panchromatic: cover glass only.
        _ => 0.97,
    }
}

impl Default for SimulatedSensor {
    fn default() -> Self {
        Self::new(Optics::default())
    }
}

impl SimulatedSensor {
    /// The sensor behind the given optics. Noise and range parameters are those of a 12-bit
    /// interline CCD camera (documented on each field's constant below).
    pub fn new(optics: Optics) -> SimulatedSensor {
        // Quantum efficiency (electrons per photon) per channel and wavelength.
        let qe = |c: usize, l: f64| silicon_qe(l) * ir_cut(l) * filter(c, l);
        // Energy responsivity ~ QE * wavelength (photons per joule grow with wavelength).
        let raw: [Curve; 4] = std::array::from_fn(|c| {
            std::array::from_fn(|i| {
                let l = wavelength_nm(i);
                qe(c, l) * l
            })
        });
        let norm = raw[3].iter().fold(0.0f64, |m, &v| m.max(v));
        let curves = raw.map(|curve| curve.map(|v| v / norm));
        // electrons/s = G * sum L(l) qe(l) (l_nm * 1e-9) / (hc) * 1 nm, with G the pixel's
        // etendue-like factor A_pix * pi T / (4 N^2); qe * l_nm = norm * curve.
        let pitch_m = optics.pixel_pitch_um * 1e-6;
        let g = pitch_m * pitch_m * std::f64::consts::PI * optics.lens_transmittance
            / (4.0 * optics.f_number * optics.f_number);
        let electrons_per_unit = g * norm * 1e-9 / HC;
        // A 12-bit camera with a 64 DN pedestal so that read noise is not clipped at 0.
        let (bit_depth, black_level, white_level) = (12, 64u16, 4095u16);
        // Full well of a 5.5 um KAI interline pixel.
        let full_well_e = 20_000.0;
        SimulatedSensor {
            curves,
            electrons_per_unit,
            optics,
            cfa: CfaTile::default(),
            bit_depth,
            black_level,
            white_level,
            full_well_e,
            // The full well spans black..white at unit gain.
            e_per_dn: full_well_e / f64::from(white_level - black_level),
            // Typical of interline CCDs at video rates.
            read_noise_e: 12.0,
            // Room-temperature interline CCD, order of magnitude.
            dark_current_e_per_s: 10.0,
        }
    }

    /// Mean signal electrons per second of each channel (R, G, B, P) for a spectral radiance in
    /// W sr^-1 m^-2 nm^-1 (without dark current).
    pub fn electron_rates(&self, radiance: &Curve) -> [f64; 4] {
        std::array::from_fn(|c| self.electrons_per_unit * integrate(&self.curves[c], radiance))
    }

    /// Mean electrons collected in an exposure (signal + dark current), capped at the full
    /// well.
    pub fn electrons(&self, rate_e_per_s: f64, exposure_s: f64) -> f64 {
        ((rate_e_per_s + self.dark_current_e_per_s) * exposure_s).clamp(0.0, self.full_well_e)
    }

    /// Noise-free raw value for `electrons` at analog `gain`, DN (black level included,
    /// clipped to white).
    pub fn dn(&self, electrons: f64, gain: f64) -> f64 {
        (f64::from(self.black_level) + electrons * gain / self.e_per_dn)
            .min(f64::from(self.white_level))
    }

    /// Standard deviation of the raw value, DN: shot noise (Poisson, variance = electrons) and
    /// read noise, both amplified by the analog gain.
    pub fn dn_sigma(&self, electrons: f64, gain: f64) -> f64 {
        (electrons.max(0.0) + self.read_noise_e * self.read_noise_e).sqrt() * gain / self.e_per_dn
    }

    /// One noisy raw sample from a mean electron count, given a standard normal draw `z`
    /// (Gaussian approximation of shot + read noise), rounded and clipped to 0..=white.
    pub fn sample_dn(&self, electrons: f64, gain: f64, z: f64) -> u16 {
        let v = self.dn(electrons, gain) + z * self.dn_sigma(electrons, gain);
        v.round().clamp(0.0, f64::from(self.white_level)) as u16
    }

    /// Radiance (W sr^-1 m^-2 nm^-1) of a D65 source with photopic luminance `y_cd_m2` in model
    /// units (`Y = 0.689903 L + 0.348322 M`).
    pub fn d65_radiance(y_cd_m2: f64) -> Curve {
        let s = Spectra::builtin();
        let y1 = crate::spectra::photopic_y(&crate::spectra::lmsr_of(&s.d65));
        s.d65.map(|v| v * y_cd_m2 / y1)
    }

    /// This sensor's calibration: A fitted by Eq. 7 against the eye in model units, a linear
    /// response, and `scale = e_per_dn / electrons_per_unit`, so that
    /// `scale * A * (Z - black) / (exposure_s * gain)` is LMSR in model units.
    pub fn calibration(&self) -> Result<SensorCalibration, CalibrationError> {
        let eye = Spectra::builtin().eye_curves_model_units();
        let a = fit_rgbp_to_lmsr(&self.curves, &eye)?;
        Ok(SensorCalibration {
            name: "mesopic simulated RGBP sensor (calibration/src/sensor.rs)".to_string(),
            cfa: self.cfa,
            bit_depth: self.bit_depth,
            black_level: self.black_level,
            white_level: self.white_level,
            response: Response::Linear,
            a,
            scale: self.e_per_dn / self.electrons_per_unit,
        })
    }

    /// The curves as a spectral CSV (`wavelength_nm,R,G,B,P`), the input of
    /// `mesopic calibrate spectral --sensor`.
    pub fn curves_csv(&self) -> String {
        let mut s = String::from(
            "# mesopic simulated RGBP sensor: energy responsivity, P peak = 1 (calibration/src/sensor.rs)\nwavelength_nm,R,G,B,P\n",
        );
        for i in 0..SAMPLES {
            s += &format!(
                "{},{:.9e},{:.9e},{:.9e},{:.9e}\n",
                WAVELENGTH_OFFSET + i,
                self.curves[0][i],
                self.curves[1][i],
                self.curves[2][i],
                self.curves[3][i]
            );
        }
        s
    }
}

/// First wavelength of the CSV rows, nm.
const WAVELENGTH_OFFSET: usize = crate::spectra::WAVELENGTH_MIN_NM;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::{luther_ives_residual, reference_illuminants};
    use crate::format::{PartialCalibration, SIMULATED_RGBP_TOML};
    use crate::linalg::matvec;
    use crate::spectra::{photopic_y, SpectralTable};

    #[test]
    fn curves_are_physically_plausible() {
        let s = SimulatedSensor::default();
        let peak = |c: &Curve| {
            c.iter().enumerate().fold(
                (0, 0.0),
                |b, (i, &v)| if v > b.1 { (i + 400, v) } else { b },
            )
        };
        assert_eq!(peak(&s.curves[3]).1, 1.0);
        // P sees more than any colour channel at every wavelength (no filter over it).
        for i in 0..SAMPLES {
            for c in 0..3 {
                assert!(
                    s.curves[3][i] > s.curves[c][i],
                    "channel {c} at {} nm",
                    400 + i
                );
            }
        }
        // Channel peaks in the order B < G < R.
        let (b, g, r) = (
            peak(&s.curves[2]).0,
            peak(&s.curves[1]).0,
            peak(&s.curves[0]).0,
        );
        assert!(b < g && g < r, "peaks B {b} G {g} R {r}");
        assert!((440..=480).contains(&b) && (520..=560).contains(&g) && (600..=650).contains(&r));
        // The IR cut leaves little past 680 nm.
        assert!(s.curves[3][290] < 0.05 * s.curves[3][200]);
    }

    #[test]
    fn luminance_and_exposure_map_to_plausible_dn() {
        let s = SimulatedSensor::default();
        // 1 cd/m^2 of D65 for 1 s at unit gain: tens of thousands of electrons in P, the
        // photon budget of a 5.5 um pixel behind an f/1.4 lens.
        let rates = s.electron_rates(&SimulatedSensor::d65_radiance(1.0));
        println!(
            "e-/s at 1 cd/m^2 D65: R {:.0} G {:.0} B {:.0} P {:.0}",
            rates[0], rates[1], rates[2], rates[3]
        );
        assert!((1e4..1e5).contains(&rates[3]), "P {}", rates[3]);
        assert!(rates[3] > 2.0 * rates[1] && rates[1] > rates[0].min(rates[2]));
        // DN scales with exposure and gain, saturates at white.
        let e = s.electrons(rates[3], 0.01);
        let d1 = s.dn(e, 1.0) - 64.0;
        let d2 = s.dn(s.electrons(rates[3], 0.02), 1.0) - 64.0;
        assert!((d2 / d1 - 2.0).abs() < 0.01);
        assert_eq!(s.dn(s.electrons(rates[3], 100.0), 1.0), 4095.0);
        // Shot noise dominates at high signal: sigma^2 in electrons is the electron count.
        let sig = s.dn_sigma(10_000.0, 1.0) * s.e_per_dn;
        assert!((sig * sig - (10_000.0 + 144.0)).abs() < 1e-6);
        assert_eq!(s.sample_dn(0.0, 1.0, -100.0), 0);
        assert_eq!(s.sample_dn(1e9, 1.0, 0.0), 4095);
    }

    #[test]
    fn simulated_sensor_luther_ives_residual_is_bounded() {
        let s = SimulatedSensor::default();
        let eye = Spectra::builtin().eye_curves_model_units();
        let a = fit_rgbp_to_lmsr(&s.curves, &eye).unwrap();
        let report = luther_ives_residual(
            &a,
            &s.curves,
            &eye,
            &Spectra::builtin().colorchecker,
            &reference_illuminants(),
        )
        .unwrap();
        println!(
            "simulated RGBP Luther-Ives residual over 24 patches x (D65, A, 4100 K): median {:.4}, max {:.4} ({})",
            report.median, report.max, report.worst
        );
        assert!(report.median < 0.05, "median {}", report.median);
        assert!(report.max < 0.25, "max {}", report.max);
        // The fit is better than doing nothing clever: the paper's Kodak A on these curves is
        // far worse (it belongs to other curves).
        let kodak = crate::Calibration::default().sensor.a;
        let other = luther_ives_residual(
            &kodak,
            &s.curves,
            &eye,
            &Spectra::builtin().colorchecker,
            &reference_illuminants(),
        )
        .unwrap();
        assert!(other.median > 5.0 * report.median);
    }

    #[test]
    fn shipped_simulated_calibration_matches_the_fit() {
        let s = SimulatedSensor::default();
        let fitted = s.calibration().unwrap();
        let shipped = PartialCalibration::from_toml_str(SIMULATED_RGBP_TOML, "simulated-rgbp.toml")
            .unwrap()
            .sensor
            .expect("simulated-rgbp.toml has [sensor]");
        assert_eq!(
            shipped, fitted,
            "regenerate with `cargo run -p mesopic-calibration --example simulated_calibration`"
        );
    }

    #[test]
    #[allow(clippy::needless_range_loop)] // indices read as the matrix formulas
    fn calibration_maps_dn_back_to_absolute_luminance() {
        // A grey (neutral_5) patch under 50 cd/m^2 D65, exposed 5 ms at gain 2: the linearised
        // DN through scale * A gives exactly what A gives on the ideal sensor response (the
        // unit chain DN -> model units is right), and the true luminance to within the fit's
        // Luther-Ives error (2.5% median).
        let s = SimulatedSensor::default();
        let cal = s.calibration().unwrap();
        let spectra = Spectra::builtin();
        let grey = &spectra.colorchecker[21].1;
        let radiance = crate::spectra::product(grey, &SimulatedSensor::d65_radiance(50.0));
        let want = photopic_y(&crate::spectra::lmsr_of(&radiance));
        let (t, gain) = (0.005, 2.0);
        let rates = s.electron_rates(&radiance);
        let b: [f64; 4] = std::array::from_fn(|c| {
            let dn = s.dn(rates[c] * t, gain); // no dark current: a noise-free check
            (dn - f64::from(cal.black_level)) / (t * gain)
        });
        let lmsr = matvec(&cal.a, &b).map(|v| v * cal.scale);
        let got = photopic_y(&lmsr);
        let eye = Spectra::builtin().eye_curves_model_units();
        let a_eye = fit_rgbp_to_lmsr(&s.curves, &eye).unwrap();
        let ideal: [f64; 4] = std::array::from_fn(|c| integrate(&s.curves[c], &radiance));
        let via_a = photopic_y(&matvec(&a_eye, &ideal));
        assert!((got / via_a - 1.0).abs() < 1e-9, "Y {got} vs {via_a}");
        println!("neutral_5 at 50 cd/m^2 D65: Y from DN {got:.4}, true {want:.4}");
        assert!((got / want - 1.0).abs() < 0.04, "Y {got} vs {want}");
        // The curves survive the CSV round trip the calibrate tool would use.
        let t = SpectralTable::from_csv_str(&s.curves_csv(), "sim.csv").unwrap();
        let curves = t.columns(["R", "G", "B", "P"], "sim.csv").unwrap();
        for c in 0..4 {
            for i in 0..SAMPLES {
                assert!(
                    (curves[c][i] - s.curves[c][i]).abs() <= 1e-8 * s.curves[c][i].abs().max(1e-3)
                );
            }
        }
    }
}
