//! Pupil models: pupil diameter (mm) from the adapting luminance (cd/m^2), pupil area (mm^2)
//! and the conversion from luminance to retinal illuminance in trolands.
//!
//! The Purkinje model of Appendix 1 keeps Kirk & O'Brien's constants, which are in trolands
//! (model.md section 5), so every cd/m^2 value is multiplied by the pupil area first. Which
//! luminance sets the pupil is the caller's choice; the model uses the luminance the viewer is
//! adapted to (see `AdaptationState::adapting_luminance` in [`super::adaptation`]).
//!
//! Three models in common use are offered (model.md section 5), `d` in mm, `L` in cd/m^2:
//! - Pokorny & Smith (default): `d = 5 - 3 tanh(0.4 log10 L)`;
//! - Moon & Spencer (1944): `d = 4.9 - 3 tanh(0.4 (log10 L + 1))`;
//! - de Groot & Gebhard (1952): `d = 10^(0.8558 - 4.01e-4 (log10 L + 8.6)^3)`.
//!
//! All three are clamped to the physiological range [`MIN_DIAMETER_MM`, `MAX_DIAMETER_MM`]
//! (the paper's "between 2mm and 8mm", section 5.2). This only matters for de Groot & Gebhard,
//! whose cubic leaves that range above about 300 cd/m^2 and below 1e-8 cd/m^2; the other two
//! stay inside it (Pokorny & Smith tends to 2 and 8 mm; Moon & Spencer to 1.9 and 7.9 mm and is
//! held at 2 mm in daylight).

/// Smallest pupil diameter, mm: the paper's lower bound (section 5.2, "between 2mm and 8mm").
pub const MIN_DIAMETER_MM: f64 = 2.0;
/// Largest pupil diameter, mm: the paper's upper bound (section 5.2).
pub const MAX_DIAMETER_MM: f64 = 8.0;
/// Luminance used in place of zero, negative or NaN input, cd/m^2: far below the rods' absolute
/// threshold (1e-6 cd/m^2), so the pupil is fully open, as it is in darkness.
pub const DARK_LUMINANCE: f64 = 1e-10;

/// A pupil-diameter formula. See the module docs for the equations.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum PupilModel {
    /// Pokorny & Smith, `d = 5 - 3 tanh(0.4 log10 L)` (the default: symmetric in log L around
    /// 1 cd/m^2, bounded by 2 and 8 mm by construction).
    #[default]
    PokornySmith,
    /// Moon & Spencer 1944, `d = 4.9 - 3 tanh(0.4 (log10 L + 1))`.
    MoonSpencer,
    /// de Groot & Gebhard 1952, `d = 10^(0.8558 - 4.01e-4 (log10 L + 8.6)^3)`.
    DeGrootGebhard,
}

impl PupilModel {
    /// Pupil diameter in mm for an adapting luminance in cd/m^2, clamped to [2, 8] mm.
    /// Zero, negative or NaN luminance counts as darkness ([`DARK_LUMINANCE`]); +inf gives the
    /// smallest pupil.
    pub fn diameter_mm(self, luminance: f64) -> f64 {
        let l = if luminance > 0.0 {
            luminance
        } else {
            DARK_LUMINANCE
        };
        let lg = l.log10();
        let d = match self {
            // Pokorny & Smith: constants 5, 3, 0.4 as in model.md section 5.
            PupilModel::PokornySmith => 5.0 - 3.0 * (0.4 * lg).tanh(),
            // Moon & Spencer: constants 4.9, 3, 0.4 and the +1 decade shift (model.md 5).
            PupilModel::MoonSpencer => 4.9 - 3.0 * (0.4 * (lg + 1.0)).tanh(),
            // de Groot & Gebhard: below log10 L = -8.6 the cube changes sign and the pupil
            // would grow without bound, so the argument is held at -8.6 (d = 7.17 mm there).
            PupilModel::DeGrootGebhard => {
                let u = (lg + 8.6).max(0.0);
                10f64.powf(0.8558 - 4.01e-4 * u * u * u)
            }
        };
        if d.is_nan() {
            // +inf luminance gives inf - inf in the cubic: treat as the brightest case.
            return MIN_DIAMETER_MM;
        }
        d.clamp(MIN_DIAMETER_MM, MAX_DIAMETER_MM)
    }

    /// Pupil area in mm^2, `pi (d/2)^2`.
    pub fn area_mm2(self, luminance: f64) -> f64 {
        area_from_diameter(self.diameter_mm(luminance))
    }
}

/// Area in mm^2 of a circular pupil of diameter `d_mm`.
pub fn area_from_diameter(d_mm: f64) -> f64 {
    std::f64::consts::PI * 0.25 * d_mm * d_mm
}

/// Retinal illuminance in trolands of a luminance `value` (cd/m^2, photopic or scotopic) seen
/// through a pupil of `area_mm2`: 1 troland = 1 cd/m^2 through 1 mm^2.
pub fn trolands(value: f64, area_mm2: f64) -> f64 {
    value * area_mm2
}

/// Luminance in cd/m^2 of a retinal illuminance in trolands through a pupil of `area_mm2`
/// (the inverse of [`trolands`]).
pub fn from_trolands(td: f64, area_mm2: f64) -> f64 {
    td / area_mm2
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pokorny_smith_known_values() {
        // log10 L = 0: tanh(0) = 0, d = 5 mm.
        assert!((PupilModel::PokornySmith.diameter_mm(1.0) - 5.0).abs() < 1e-12);
        // L = 1000: tanh(1.2) = 0.833655, d = 5 - 2.500964 = 2.499036 mm.
        assert!((PupilModel::PokornySmith.diameter_mm(1000.0) - 2.499036).abs() < 1e-5);
        // L = 1e-3: tanh(-1.2) = -0.833655, d = 7.500964 mm.
        assert!((PupilModel::PokornySmith.diameter_mm(1e-3) - 7.500964).abs() < 1e-5);
    }

    #[test]
    fn moon_spencer_and_de_groot_known_values() {
        // Moon & Spencer at L = 0.1: log10 L + 1 = 0, d = 4.9 mm.
        assert!((PupilModel::MoonSpencer.diameter_mm(0.1) - 4.9).abs() < 1e-12);
        // de Groot & Gebhard at L = 1: (0 + 8.6)^3 = 636.056, 4.01e-4 * 636.056 = 0.255058,
        // 10^(0.8558 - 0.255058) = 10^0.600742 = 3.98784 mm.
        assert!((PupilModel::DeGrootGebhard.diameter_mm(1.0) - 3.98784).abs() < 1e-4);
        // Below -8.6 decades the argument is held: d = 10^0.8558 = 7.1746 mm.
        assert!((PupilModel::DeGrootGebhard.diameter_mm(1e-12) - 7.1746).abs() < 1e-3);
    }

    #[test]
    fn all_models_shrink_with_luminance_and_stay_in_range() {
        for model in [
            PupilModel::PokornySmith,
            PupilModel::MoonSpencer,
            PupilModel::DeGrootGebhard,
        ] {
            let mut prev = f64::INFINITY;
            for i in -80..=80 {
                let l = 10f64.powf(i as f64 / 10.0);
                let d = model.diameter_mm(l);
                assert!(
                    (MIN_DIAMETER_MM..=MAX_DIAMETER_MM).contains(&d),
                    "{model:?} {l}: {d}"
                );
                assert!(d <= prev + 1e-12, "{model:?} not monotonic at {l}");
                prev = d;
            }
        }
    }

    #[test]
    fn bad_luminance_is_darkness_not_a_panic() {
        for model in [
            PupilModel::PokornySmith,
            PupilModel::MoonSpencer,
            PupilModel::DeGrootGebhard,
        ] {
            let dark = model.diameter_mm(DARK_LUMINANCE);
            assert_eq!(model.diameter_mm(0.0), dark);
            assert_eq!(model.diameter_mm(-3.0), dark);
            assert_eq!(model.diameter_mm(f64::NAN), dark);
            assert_eq!(model.diameter_mm(f64::INFINITY), MIN_DIAMETER_MM);
        }
    }

    #[test]
    fn troland_round_trip() {
        // 5 mm pupil: area = pi * 6.25 = 19.634954 mm^2; 2 cd/m^2 -> 39.269908 td.
        let a = PupilModel::PokornySmith.area_mm2(1.0);
        assert!((a - 19.634954).abs() < 1e-5);
        assert!((trolands(2.0, a) - 39.269908).abs() < 1e-5);
        assert!((from_trolands(trolands(2.0, a), a) - 2.0).abs() < 1e-12);
    }
}
