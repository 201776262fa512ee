//! Spectral test scenes: surfaces with spectral reflectances under a spectral illuminant at an
//! absolute luminance, rendered through the [`SimulatedSensor`] into raw RGBP mosaics (with or
//! without noise). The end-to-end tests use them now; the virtual camera can reuse them.
//!
//! A [`Scene`] is a palette of spectral radiances (W sr^-1 m^-2 nm^-1) and one palette index
//! per pixel, so a full-size frame needs two bytes per pixel, not a spectrum per pixel.
//! [`Scene::colorchecker`] builds the 24-patch ColorChecker Classic (6 columns x 4 rows, chart
//! order, N. Ohta's reflectances) on a flat grey surround. [`Scene::truth_lmsr`] gives each
//! surface's LMSR in model units (model.md section 0), the reference a pipeline's output is
//! compared with; [`Scene::mosaic`] gives the raw DN one exposure would read out.

use crate::error::CalibrationError;
use crate::sensor::SimulatedSensor;
use crate::spectra::{lmsr_of, photopic_y, product, scaled, Curve, Spectra};

/// Reflectance of the chart's surround: a flat 18% grey, the photographer's mid grey, so the
/// surround neither dominates the tone mapping nor disappears in it.
pub const SURROUND_REFLECTANCE: f64 = 0.18;

/// Geometry of a chart: square patches of `patch` pixels with `gap` pixels of surround between
/// them and around the border.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChartLayout {
    /// Patch side, pixels.
    pub patch: usize,
    /// Surround between patches and at the border, pixels.
    pub gap: usize,
}

impl Default for ChartLayout {
    /// 32-pixel patches with 8-pixel gaps: a 248 x 168 chart, a whole number of 4x4 CFA tiles,
    /// with patch centres far enough from the edges (12 px) for the demosaicer's reach.
    fn default() -> Self {
        ChartLayout { patch: 32, gap: 8 }
    }
}

/// Columns and rows of the ColorChecker Classic.
const CHART_COLUMNS: usize = 6;
const CHART_ROWS: usize = 4;

/// How raw samples are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Noise {
    /// The mean DN, rounded: no shot noise, no read noise.
    None,
    /// Shot and read noise (Gaussian approximation, [`SimulatedSensor::sample_dn`]) from a
    /// seeded generator: the same seed gives the same frame.
    Seeded(u64),
}

/// A scene: a palette of spectral radiances and a palette index per pixel.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    pub width: usize,
    pub height: usize,
    /// Named spectral radiances, W sr^-1 m^-2 nm^-1.
    pub surfaces: Vec<(String, Curve)>,
    /// Row-major palette index of every pixel.
    pub index: Vec<u16>,
    /// Pixel rectangles `(x, y, w, h)` of the surfaces that are patches (chart order), empty
    /// for scenes that are not charts.
    pub patches: Vec<(usize, usize, usize, usize)>,
}

/// The illuminant scaled so that a perfect white reflector under it has photopic luminance
/// `white_cd_m2` (model units: `Y = 0.689903 L + 0.348322 M`).
pub fn illuminant_at(illuminant: &Curve, white_cd_m2: f64) -> Result<Curve, CalibrationError> {
    let y = photopic_y(&lmsr_of(illuminant));
    if !(white_cd_m2.is_finite() && white_cd_m2 > 0.0) {
        return Err(CalibrationError::fit(
            "scene",
            format!("white luminance {white_cd_m2}; expected a positive cd/m^2"),
        ));
    }
    if !(y.is_finite() && y > 0.0) {
        return Err(CalibrationError::fit(
            "scene",
            "the illuminant has no photopic luminance",
        ));
    }
    Ok(scaled(illuminant, white_cd_m2 / y))
}

impl Scene {
    /// The ColorChecker Classic under `illuminant` (any scale; it is normalised so that a
    /// perfect white reflector has `white_cd_m2`), on a flat [`SURROUND_REFLECTANCE`] grey.
    /// Palette: the 24 patches in chart order (indices 0..24, `white` is 18, `black` 23), then
    /// the surround (24).
    pub fn colorchecker(
        illuminant: &Curve,
        white_cd_m2: f64,
        layout: ChartLayout,
    ) -> Result<Scene, CalibrationError> {
        if layout.patch == 0 {
            return Err(CalibrationError::fit("scene", "patch size must be > 0"));
        }
        let e = illuminant_at(illuminant, white_cd_m2)?;
        let spectra = Spectra::builtin();
        let mut surfaces: Vec<(String, Curve)> = spectra
            .colorchecker
            .iter()
            .map(|(name, r)| (name.clone(), product(r, &e)))
            .collect();
        surfaces.push(("surround".to_string(), scaled(&e, SURROUND_REFLECTANCE)));
        let surround = (surfaces.len() - 1) as u16;
        let step = layout.patch + layout.gap;
        let width = CHART_COLUMNS * step + layout.gap;
        let height = CHART_ROWS * step + layout.gap;
        let mut index = vec![surround; width * height];
        let mut patches = Vec::with_capacity(CHART_COLUMNS * CHART_ROWS);
        for row in 0..CHART_ROWS {
            for col in 0..CHART_COLUMNS {
                let (x0, y0) = (layout.gap + col * step, layout.gap + row * step);
                let k = (row * CHART_COLUMNS + col) as u16;
                for y in y0..y0 + layout.patch {
                    index[y * width + x0..y * width + x0 + layout.patch].fill(k);
                }
                patches.push((x0, y0, layout.patch, layout.patch));
            }
        }
        Ok(Scene {
            width,
            height,
            surfaces,
            index,
            patches,
        })
    }

    /// LMSR of surface `k` in model units (L, M, S in cd/m^2-like units, R scotopic cd/m^2).
    pub fn truth_lmsr(&self, k: usize) -> [f64; 4] {
        lmsr_of(&self.surfaces[k].1)
    }

    /// The largest photopic luminance of any surface, cd/m^2.
    pub fn max_luminance(&self) -> f64 {
        (0..self.surfaces.len())
            .map(|k| photopic_y(&self.truth_lmsr(k)))
            .fold(0.0, f64::max)
    }

    /// The raw mosaic (row-major, `width * height` DN, black level included) that `sensor`
    /// reads out after `exposure_s` at analogue `gain`, through the sensor's CFA.
    pub fn mosaic(
        &self,
        sensor: &SimulatedSensor,
        exposure_s: f64,
        gain: f64,
        noise: Noise,
    ) -> Result<Vec<u16>, CalibrationError> {
        if !(exposure_s.is_finite() && exposure_s > 0.0 && gain.is_finite() && gain > 0.0) {
            return Err(CalibrationError::fit(
                "scene",
                format!("exposure {exposure_s} s at gain {gain}: both must be positive"),
            ));
        }
        // Mean electrons of every surface in every channel, once.
        let electrons: Vec<[f64; 4]> = self
            .surfaces
            .iter()
            .map(|(_, radiance)| {
                let rates = sensor.electron_rates(radiance);
                rates.map(|r| sensor.electrons(r, exposure_s))
            })
            .collect();
        let mut rng = match noise {
            Noise::None => None,
            Noise::Seeded(seed) => Some(Gaussian::new(seed)),
        };
        let mut out = vec![0u16; self.width * self.height];
        for y in 0..self.height {
            for x in 0..self.width {
                let i = y * self.width + x;
                let c = sensor.cfa.channel_at(x, y).index();
                let e = electrons[self.index[i] as usize][c];
                out[i] = match rng.as_mut() {
                    None => sensor
                        .dn(e, gain)
                        .round()
                        .clamp(0.0, f64::from(sensor.white_level))
                        as u16,
                    Some(g) => sensor.sample_dn(e, gain, g.draw()),
                };
            }
        }
        Ok(out)
    }
}

/// Standard normal draws from a seeded splitmix64 generator (Box-Muller): deterministic and
/// dependency-free, good enough for sensor noise.
#[derive(Debug, Clone)]
pub struct Gaussian {
    state: u64,
    spare: Option<f64>,
}

impl Gaussian {
    pub fn new(seed: u64) -> Gaussian {
        Gaussian {
            state: seed,
            spare: None,
        }
    }

    fn uniform(&mut self) -> f64 {
        // splitmix64 (Steele, Lea & Flood 2014): its constants are the published ones.
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        // 53 random bits in (0, 1]: never 0, so the logarithm below is finite.
        ((z >> 11) + 1) as f64 / (1u64 << 53) as f64
    }

    /// The next standard normal draw.
    pub fn draw(&mut self) -> f64 {
        if let Some(s) = self.spare.take() {
            return s;
        }
        let (u1, u2) = (self.uniform(), self.uniform());
        let r = (-2.0 * u1.ln()).sqrt();
        let t = 2.0 * std::f64::consts::PI * u2;
        self.spare = Some(r * t.sin());
        r * t.cos()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chart_geometry_and_luminance() {
        let d65 = Spectra::builtin().d65;
        let s = Scene::colorchecker(&d65, 1000.0, ChartLayout::default()).unwrap();
        assert_eq!((s.width, s.height), (248, 168));
        assert_eq!(s.patches.len(), 24);
        // A perfect reflector would be 1000 cd/m^2; the surround is 18% of it.
        let y = |k: usize| photopic_y(&s.truth_lmsr(k));
        assert!((y(24) - 180.0).abs() < 1e-6, "{}", y(24));
        // The white patch reflects about 90%, the black about 3%.
        assert!((850.0..950.0).contains(&y(18)), "{}", y(18));
        assert!((20.0..40.0).contains(&y(23)), "{}", y(23));
        // Pixels inside patch 7 (orange) carry its index; the gaps the surround's.
        let (x, yy, w, h) = s.patches[6];
        assert_eq!(s.index[(yy + h / 2) * s.width + x + w / 2], 6);
        assert_eq!(s.index[(yy - 1) * s.width + x], 24);
    }

    #[test]
    fn mosaic_follows_the_sensor_model() {
        let d65 = Spectra::builtin().d65;
        let s = Scene::colorchecker(&d65, 100.0, ChartLayout { patch: 8, gap: 4 }).unwrap();
        let sensor = SimulatedSensor::default();
        let t = 0.002;
        let raw = s.mosaic(&sensor, t, 1.0, Noise::None).unwrap();
        // The centre of the white patch: DN = black + electrons / e_per_dn.
        let (x0, y0, w, h) = s.patches[18];
        let (x, y) = (x0 + w / 2, y0 + h / 2);
        let c = sensor.cfa.channel_at(x, y).index();
        let e = sensor.electrons(sensor.electron_rates(&s.surfaces[18].1)[c], t);
        let want = (64.0 + e / sensor.e_per_dn).round() as u16;
        assert_eq!(raw[y * s.width + x], want);
        // Noise: same seed, same frame; the mean stays on the noise-free value.
        let a = s.mosaic(&sensor, t, 1.0, Noise::Seeded(7)).unwrap();
        let b = s.mosaic(&sensor, t, 1.0, Noise::Seeded(7)).unwrap();
        assert_eq!(a, b);
        let mean_diff: f64 = a
            .iter()
            .zip(&raw)
            .map(|(&p, &q)| f64::from(p) - f64::from(q))
            .sum::<f64>()
            / a.len() as f64;
        assert!(mean_diff.abs() < 0.5, "{mean_diff}");
        assert!(a != raw);
        assert!(s.mosaic(&sensor, 0.0, 1.0, Noise::None).is_err());
        assert!(Scene::colorchecker(&d65, -1.0, ChartLayout::default()).is_err());
    }

    #[test]
    fn gaussian_draws_have_unit_variance() {
        let mut g = Gaussian::new(42);
        let n = 100_000;
        let v: Vec<f64> = (0..n).map(|_| g.draw()).collect();
        let mean = v.iter().sum::<f64>() / n as f64;
        let var = v.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n as f64;
        assert!(
            mean.abs() < 0.02 && (var - 1.0).abs() < 0.02,
            "{mean} {var}"
        );
    }
}
