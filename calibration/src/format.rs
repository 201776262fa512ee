//! The calibration file: a TOML document with up to three sections, `[sensor]`, `[display]`
//! and `[viewer]`, validated on load (every error names the file and the key). The format is
//! documented key by key in `calibration/README.md`.
//!
//! A file may hold any subset of the sections; a missing section is taken from the shipped
//! default ([`Calibration::default`], the Kodak TRUESENSE sensor of the paper's Appendix 2
//! with the Apple Cinema HD display and the default viewer). So one file can hold a whole
//! calibration (`mesopic --calibration C.toml`), and a sensor-only file (such as the shipped
//! `simulated-rgbp.toml`) is a complete calibration with the default display.

use crate::error::CalibrationError;
use mesopic_pipeline::CfaTile;
use serde::Deserialize;
use std::fmt::Write as _;
use std::sync::OnceLock;

/// The shipped sensor file: the paper's Kodak TRUESENSE RGBP sensor (Appendix 2 matrix A).
pub const KODAK_TRUESENSE_TOML: &str = include_str!("../data/kodak-truesense.toml");
/// The shipped display file: the paper's Apple Cinema HD display (Appendix 2 matrix M).
pub const APPLE_CINEMA_HD_TOML: &str = include_str!("../data/apple-cinema-hd.toml");
/// The simulated RGBP sensor's calibration (see [`crate::sensor::SimulatedSensor`]).
pub const SIMULATED_RGBP_TOML: &str = include_str!("../data/simulated-rgbp.toml");

/// Bit depths a sensor may have: raw samples are 8-16 bit (model.md section 1).
const BIT_DEPTHS: std::ops::RangeInclusive<u32> = 8..=16;
/// Default bit depth: the Bobcat camera of the paper reads out at most 12 bits.
const DEFAULT_BIT_DEPTH: u32 = 12;
/// Default display peak luminance, cd/m^2: a common office setting (the paper gives none).
const DEFAULT_PEAK_LUMINANCE: f64 = 100.0;
/// Range of a display gamma exponent that is physically meaningful.
const GAMMA_RANGE: std::ops::RangeInclusive<f64> = 0.1..=10.0;
/// Range of a fixed pupil diameter, mm: human pupils span about 2-8 mm; 1-10 leaves room for
/// artificial pupils without accepting nonsense.
const PUPIL_RANGE_MM: std::ops::RangeInclusive<f64> = 1.0..=10.0;

/// A complete calibration: sensor, display and viewer.
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    pub sensor: SensorCalibration,
    pub display: DisplayCalibration,
    pub viewer: ViewerCalibration,
}

/// The sensor: mosaic layout, sample range, response and the RGBP -> LMSR matrix.
///
/// Linear sensor values are `b = response(Z) / (exposure_s * gain)` (DN above black per second
/// at unit gain; `response(Z) = Z - black_level` for a linear sensor), and
/// `LMSR = scale * A b` in model units (model.md section 0).
#[derive(Debug, Clone, PartialEq)]
pub struct SensorCalibration {
    /// Free text naming the sensor.
    pub name: String,
    /// The CFA tile.
    pub cfa: CfaTile,
    /// Bits per raw sample, 8..=16.
    pub bit_depth: u32,
    /// Raw value of no light, DN.
    pub black_level: u16,
    /// Raw value at and above which a sample is saturated, DN.
    pub white_level: u16,
    /// The camera response: linear, or a per-channel LUT.
    pub response: Response,
    /// RGBP -> LMSR, rows L, M, S, R, columns R, G, B, P (Eq. 8).
    pub a: [[f64; 4]; 4],
    /// Absolute scale: multiplies `A b` to give model units.
    pub scale: f64,
}

/// The camera response `g^-1`: raw code to linear value (DN above black).
#[derive(Debug, Clone, PartialEq)]
pub enum Response {
    /// `Z - black_level`, clipped at 0.
    Linear,
    /// A per-channel table, linearly interpolated between its codes.
    Lut(ResponseLut),
}

/// A response table: at raw code `codes[k]`, channel `c` (R, G, B, P) has linear value
/// `values[c][k]`. Codes strictly increase; values never decrease.
#[derive(Debug, Clone, PartialEq)]
pub struct ResponseLut {
    pub codes: Vec<f64>,
    pub values: [Vec<f64>; 4],
}

impl ResponseLut {
    /// The linear value of raw code `z` on channel `c` (0..4 = R, G, B, P), by linear
    /// interpolation; codes outside the table take the end values.
    pub fn eval(&self, c: usize, z: f64) -> f64 {
        let (codes, vals) = (&self.codes, &self.values[c]);
        if z <= codes[0] {
            return vals[0];
        }
        let k = codes.partition_point(|&x| x <= z);
        if k >= codes.len() {
            return vals[vals.len() - 1];
        }
        let t = (z - codes[k - 1]) / (codes[k] - codes[k - 1]);
        vals[k - 1] + t * (vals[k] - vals[k - 1])
    }
}

/// The display: LMSR -> RGB matrix, transfer function, peak luminance.
#[derive(Debug, Clone, PartialEq)]
pub struct DisplayCalibration {
    /// Free text naming the display.
    pub name: String,
    /// LMSR -> linear display RGB, rows R, G, B, columns L, M, S, R (Eq. 10).
    pub m: [[f64; 4]; 3],
    /// The encoding from linear RGB to code values.
    pub transfer: TransferFunction,
    /// Luminance of full white, cd/m^2.
    pub peak_luminance: f64,
}

/// A display transfer function (linear light -> encoded value).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TransferFunction {
    /// IEC 61966-2-1 sRGB.
    Srgb,
    /// A pure power law `encoded = linear^(1/gamma)`.
    Gamma(f64),
    /// No encoding (encoded = linear).
    Linear,
}

/// The viewer: the pupil model that converts cd/m^2 to trolands (model.md section 5).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ViewerCalibration {
    pub pupil: PupilModel,
}

/// A pupil model: pupil diameter (mm) from the adapting luminance (cd/m^2), model.md 5.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum PupilModel {
    /// Pokorny & Smith: `d = 5 - 3 tanh(0.4 log10 L)` (2.50 mm at 1000 cd/m^2, model.md's case).
    #[default]
    PokornySmith,
    /// Moon & Spencer: `d = 4.9 - 3 tanh(0.4 (log10 L + 1))`.
    MoonSpencer,
    /// de Groot & Gebhard: `d = 10^(0.8558 - 4.01e-4 (log10 L + 8.6)^3)`.
    DeGrootGebhard,
    /// A fixed diameter, mm.
    Fixed(f64),
}

/// Luminance floor for the pupil formulas, cd/m^2: they take log10 L; below the rods' range
/// (1e-6) the pupil is fully open anyway.
const PUPIL_MIN_LUMINANCE: f64 = 1e-8;

impl PupilModel {
    /// The name used in calibration files.
    pub fn name(&self) -> &'static str {
        match self {
            PupilModel::PokornySmith => "pokorny-smith",
            PupilModel::MoonSpencer => "moon-spencer",
            PupilModel::DeGrootGebhard => "de-groot-gebhard",
            PupilModel::Fixed(_) => "fixed",
        }
    }

    /// Pupil diameter, mm, for an adapting luminance in cd/m^2.
    pub fn diameter_mm(&self, adapting_cd_m2: f64) -> f64 {
        let lg = adapting_cd_m2.max(PUPIL_MIN_LUMINANCE).log10();
        match *self {
            PupilModel::PokornySmith => 5.0 - 3.0 * (0.4 * lg).tanh(),
            PupilModel::MoonSpencer => 4.9 - 3.0 * (0.4 * (lg + 1.0)).tanh(),
            PupilModel::DeGrootGebhard => 10f64.powf(0.8558 - 4.01e-4 * (lg + 8.6).powi(3)),
            PupilModel::Fixed(d) => d,
        }
    }

    /// Pupil area, mm^2 (trolands = cd/m^2 times this).
    pub fn area_mm2(&self, adapting_cd_m2: f64) -> f64 {
        let r = 0.5 * self.diameter_mm(adapting_cd_m2);
        std::f64::consts::PI * r * r
    }
}

/// A calibration file's sections, each present or not.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PartialCalibration {
    pub sensor: Option<SensorCalibration>,
    pub display: Option<DisplayCalibration>,
    pub viewer: Option<ViewerCalibration>,
}

impl PartialCalibration {
    /// Reads and validates a calibration file that may hold any of the sections.
    pub fn load(path: impl AsRef<std::path::Path>) -> Result<Self, CalibrationError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|e| CalibrationError::Io {
            path: path.display().to_string(),
            detail: e.to_string(),
        })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// Parses and validates calibration TOML; `origin` names it in errors.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, CalibrationError> {
        let raw: RawFile = toml::from_str(text).map_err(|e| map_toml_error(text, origin, &e))?;
        Ok(PartialCalibration {
            sensor: raw.sensor.map(|s| s.validate(origin)).transpose()?,
            display: raw.display.map(|d| d.validate(origin)).transpose()?,
            viewer: raw.viewer.map(|v| v.validate(origin)).transpose()?,
        })
    }

    /// Each section from `self` if present, else from `other`.
    pub fn or(self, other: PartialCalibration) -> PartialCalibration {
        PartialCalibration {
            sensor: self.sensor.or(other.sensor),
            display: self.display.or(other.display),
            viewer: self.viewer.or(other.viewer),
        }
    }

    /// The complete calibration: missing sections from [`Calibration::default`].
    pub fn complete(self) -> Calibration {
        let d = Calibration::default();
        Calibration {
            sensor: self.sensor.unwrap_or(d.sensor),
            display: self.display.unwrap_or(d.display),
            viewer: self.viewer.unwrap_or(d.viewer),
        }
    }
}

impl Calibration {
    /// Reads a calibration file; sections it lacks come from the shipped default.
    pub fn load(path: impl AsRef<std::path::Path>) -> Result<Calibration, CalibrationError> {
        Ok(PartialCalibration::load(path)?.complete())
    }

    /// Parses calibration TOML (`origin` names it in errors); sections it lacks come from the
    /// shipped default.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Calibration, CalibrationError> {
        Ok(PartialCalibration::from_toml_str(text, origin)?.complete())
    }

    /// The calibration as TOML with all three sections, loadable by [`Calibration::load`].
    pub fn to_toml_string(&self) -> String {
        format!(
            "{}\n{}\n{}",
            self.sensor.to_toml_section(),
            self.display.to_toml_section(),
            self.viewer.to_toml_section()
        )
    }
}

impl Default for Calibration {
    /// The shipped pair: `data/kodak-truesense.toml` (sensor) merged with
    /// `data/apple-cinema-hd.toml` (display), and the default viewer.
    fn default() -> Self {
        static DEFAULT: OnceLock<Calibration> = OnceLock::new();
        DEFAULT
            .get_or_init(|| {
                let kodak =
                    PartialCalibration::from_toml_str(KODAK_TRUESENSE_TOML, "kodak-truesense.toml")
                        .expect("shipped kodak-truesense.toml is valid");
                let apple =
                    PartialCalibration::from_toml_str(APPLE_CINEMA_HD_TOML, "apple-cinema-hd.toml")
                        .expect("shipped apple-cinema-hd.toml is valid");
                let merged = kodak.or(apple);
                Calibration {
                    sensor: merged.sensor.expect("kodak-truesense.toml has [sensor]"),
                    display: merged.display.expect("apple-cinema-hd.toml has [display]"),
                    viewer: merged.viewer.unwrap_or_default(),
                }
            })
            .clone()
    }
}

/// A TOML float that reads back exactly (`1.0`, not `1`).
fn float(v: f64) -> String {
    format!("{v:?}")
}

fn matrix_toml<const R: usize, const C: usize>(m: &[[f64; C]; R]) -> String {
    let rows: Vec<String> = m
        .iter()
        .map(|row| {
            format!(
                "  [{}],",
                row.iter().map(|v| float(*v)).collect::<Vec<_>>().join(", ")
            )
        })
        .collect();
    format!("[\n{}\n]", rows.join("\n"))
}

fn quote(s: &str) -> String {
    // serde/toml string escaping through toml::Value's Display.
    toml::Value::String(s.to_string()).to_string()
}

impl SensorCalibration {
    /// This sensor as a `[sensor]` TOML section.
    pub fn to_toml_section(&self) -> String {
        let mut s = String::from("[sensor]\n");
        let _ = writeln!(s, "name = {}", quote(&self.name));
        let cfa = self
            .cfa
            .pfnc_name()
            .map(str::to_string)
            .unwrap_or_else(|| self.cfa.to_string());
        let _ = writeln!(s, "cfa = {}", quote(&cfa));
        let _ = writeln!(s, "bit_depth = {}", self.bit_depth);
        let _ = writeln!(s, "black_level = {}", self.black_level);
        let _ = writeln!(s, "white_level = {}", self.white_level);
        let _ = writeln!(s, "scale = {}", float(self.scale));
        let _ = writeln!(s, "a = {}", matrix_toml(&self.a));
        match &self.response {
            Response::Linear => {
                let _ = writeln!(s, "response = \"linear\"");
            }
            Response::Lut(lut) => {
                let list = |v: &[f64]| v.iter().map(|x| float(*x)).collect::<Vec<_>>().join(", ");
                let _ = writeln!(s, "\n[sensor.response]");
                let _ = writeln!(s, "codes = [{}]", list(&lut.codes));
                for (name, vals) in ["r", "g", "b", "p"].iter().zip(lut.values.iter()) {
                    let _ = writeln!(s, "{name} = [{}]", list(vals));
                }
            }
        }
        s
    }
}

impl DisplayCalibration {
    /// This display as a `[display]` TOML section.
    pub fn to_toml_section(&self) -> String {
        let mut s = String::from("[display]\n");
        let _ = writeln!(s, "name = {}", quote(&self.name));
        match self.transfer {
            TransferFunction::Srgb => s += "transfer = \"srgb\"\n",
            TransferFunction::Linear => s += "transfer = \"linear\"\n",
            TransferFunction::Gamma(g) => {
                let _ = writeln!(s, "transfer = \"gamma\"\ngamma = {}", float(g));
            }
        }
        let _ = writeln!(s, "peak_luminance = {}", float(self.peak_luminance));
        let _ = writeln!(s, "m = {}", matrix_toml(&self.m));
        s
    }
}

impl ViewerCalibration {
    /// This viewer as a `[viewer]` TOML section.
    pub fn to_toml_section(&self) -> String {
        let mut s = String::from("[viewer]\n");
        let _ = writeln!(s, "pupil = \"{}\"", self.pupil.name());
        if let PupilModel::Fixed(d) = self.pupil {
            let _ = writeln!(s, "pupil_diameter_mm = {}", float(d));
        }
        s
    }
}

// ---------------------------------------------------------------------------------------------
// Parsing: serde reads the file into loosely typed raw sections (unknown keys rejected), then
// each section is validated by hand so that every error names its key.

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawFile {
    sensor: Option<RawSensor>,
    display: Option<RawDisplay>,
    viewer: Option<RawViewer>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSensor {
    name: Option<String>,
    cfa: Option<String>,
    bit_depth: Option<i64>,
    black_level: Option<i64>,
    white_level: Option<i64>,
    response: Option<toml::Value>,
    a: Option<toml::Value>,
    scale: Option<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawDisplay {
    name: Option<String>,
    m: Option<toml::Value>,
    transfer: Option<String>,
    gamma: Option<f64>,
    peak_luminance: Option<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawViewer {
    pupil: Option<String>,
    pupil_diameter_mm: Option<f64>,
}

fn type_name(v: &toml::Value) -> &'static str {
    match v {
        toml::Value::String(_) => "a string",
        toml::Value::Integer(_) => "an integer",
        toml::Value::Float(_) => "a float",
        toml::Value::Boolean(_) => "a boolean",
        toml::Value::Datetime(_) => "a date",
        toml::Value::Array(_) => "an array",
        toml::Value::Table(_) => "a table",
    }
}

/// A finite number from a TOML integer or float.
fn number(origin: &str, key: &str, at: &str, v: &toml::Value) -> Result<f64, CalibrationError> {
    let x = match v {
        toml::Value::Integer(i) => *i as f64,
        toml::Value::Float(f) => *f,
        other => {
            return Err(CalibrationError::toml(
                origin,
                key,
                format!("{at}expected a number, got {}", type_name(other)),
            ))
        }
    };
    if !x.is_finite() {
        return Err(CalibrationError::toml(
            origin,
            key,
            format!("{at}{x} is not a finite number"),
        ));
    }
    Ok(x)
}

fn finite(origin: &str, key: &str, x: f64) -> Result<f64, CalibrationError> {
    if x.is_finite() {
        Ok(x)
    } else {
        Err(CalibrationError::toml(
            origin,
            key,
            format!("{x} is not a finite number"),
        ))
    }
}

fn positive(origin: &str, key: &str, x: f64) -> Result<f64, CalibrationError> {
    let x = finite(origin, key, x)?;
    if x > 0.0 {
        Ok(x)
    } else {
        Err(CalibrationError::toml(
            origin,
            key,
            format!("must be positive, got {x}"),
        ))
    }
}

fn matrix<const R: usize, const C: usize>(
    origin: &str,
    key: &str,
    v: &toml::Value,
) -> Result<[[f64; C]; R], CalibrationError> {
    let shape = format!("expected {R} rows of {C} numbers");
    let rows = match v {
        toml::Value::Array(rows) => rows,
        other => {
            return Err(CalibrationError::toml(
                origin,
                key,
                format!("{shape}, got {}", type_name(other)),
            ))
        }
    };
    if rows.len() != R {
        return Err(CalibrationError::toml(
            origin,
            key,
            format!("{shape}, got {} rows", rows.len()),
        ));
    }
    let mut out = [[0.0; C]; R];
    for (i, row) in rows.iter().enumerate() {
        let cells = match row {
            toml::Value::Array(cells) => cells,
            other => {
                return Err(CalibrationError::toml(
                    origin,
                    key,
                    format!("{shape}, row {} is {}", i + 1, type_name(other)),
                ))
            }
        };
        if cells.len() != C {
            return Err(CalibrationError::toml(
                origin,
                key,
                format!("{shape}, row {} has {} numbers", i + 1, cells.len()),
            ));
        }
        for (j, cell) in cells.iter().enumerate() {
            out[i][j] = number(
                origin,
                key,
                &format!("row {}, column {}: ", i + 1, j + 1),
                cell,
            )?;
        }
    }
    Ok(out)
}

fn number_list(origin: &str, key: &str, v: &toml::Value) -> Result<Vec<f64>, CalibrationError> {
    match v {
        toml::Value::Array(cells) => cells
            .iter()
            .enumerate()
            .map(|(i, c)| number(origin, key, &format!("entry {}: ", i + 1), c))
            .collect(),
        other => Err(CalibrationError::toml(
            origin,
            key,
            format!("expected an array of numbers, got {}", type_name(other)),
        )),
    }
}

fn response(origin: &str, v: &toml::Value, max_code: f64) -> Result<Response, CalibrationError> {
    const KEY: &str = "sensor.response";
    const EXPECTED: &str =
        "expected \"linear\" or a table [sensor.response] with codes, r, g, b, p";
    let table = match v {
        toml::Value::String(s) if s == "linear" => return Ok(Response::Linear),
        toml::Value::String(s) => {
            return Err(CalibrationError::toml(
                origin,
                KEY,
                format!("{EXPECTED}, got {s:?}"),
            ))
        }
        toml::Value::Table(t) => t,
        other => {
            return Err(CalibrationError::toml(
                origin,
                KEY,
                format!("{EXPECTED}, got {}", type_name(other)),
            ))
        }
    };
    const NAMES: [&str; 5] = ["codes", "r", "g", "b", "p"];
    if let Some(k) = table.keys().find(|k| !NAMES.contains(&k.as_str())) {
        return Err(CalibrationError::toml(
            origin,
            format!("{KEY}.{k}"),
            "unknown key (expected codes, r, g, b, p)",
        ));
    }
    let get = |name: &str| -> Result<Vec<f64>, CalibrationError> {
        let key = format!("{KEY}.{name}");
        let v = table.get(name).ok_or_else(|| {
            CalibrationError::toml(
                origin,
                &key,
                "missing (a response table needs codes, r, g, b, p)",
            )
        })?;
        number_list(origin, &key, v)
    };
    let codes = get("codes")?;
    if codes.len() < 2 {
        return Err(CalibrationError::toml(
            origin,
            format!("{KEY}.codes"),
            format!("needs at least 2 entries, got {}", codes.len()),
        ));
    }
    for k in 0..codes.len() {
        if codes[k] < 0.0 || codes[k] > max_code {
            return Err(CalibrationError::toml(
                origin,
                format!("{KEY}.codes"),
                format!(
                    "entry {}: code {} is outside 0..={max_code} (bit_depth)",
                    k + 1,
                    codes[k]
                ),
            ));
        }
        if k > 0 && codes[k] <= codes[k - 1] {
            return Err(CalibrationError::toml(
                origin,
                format!("{KEY}.codes"),
                format!(
                    "codes must strictly increase: entry {} is {} after {}",
                    k + 1,
                    codes[k],
                    codes[k - 1]
                ),
            ));
        }
    }
    let mut values: [Vec<f64>; 4] = Default::default();
    for (c, name) in ["r", "g", "b", "p"].iter().enumerate() {
        let key = format!("{KEY}.{name}");
        let v = get(name)?;
        if v.len() != codes.len() {
            return Err(CalibrationError::toml(
                origin,
                &key,
                format!("has {} entries, codes has {}", v.len(), codes.len()),
            ));
        }
        for k in 1..v.len() {
            if v[k] < v[k - 1] {
                return Err(CalibrationError::toml(
                    origin,
                    &key,
                    format!(
                        "not monotonic: {} at code {} is below {} at code {} (a response never \
                         decreases)",
                        v[k],
                        codes[k],
                        v[k - 1],
                        codes[k - 1]
                    ),
                ));
            }
        }
        values[c] = v;
    }
    Ok(Response::Lut(ResponseLut { codes, values }))
}

fn integer_in(
    origin: &str,
    key: &str,
    v: i64,
    range: std::ops::RangeInclusive<i64>,
) -> Result<i64, CalibrationError> {
    if range.contains(&v) {
        Ok(v)
    } else {
        Err(CalibrationError::toml(
            origin,
            key,
            format!("{v} is outside {}..={}", range.start(), range.end()),
        ))
    }
}

impl RawSensor {
    fn validate(self, origin: &str) -> Result<SensorCalibration, CalibrationError> {
        let cfa = match &self.cfa {
            Some(text) => CfaTile::parse(text)
                .map_err(|e| CalibrationError::toml(origin, "sensor.cfa", e.to_string()))?,
            None => CfaTile::default(),
        };
        let bit_depth = match self.bit_depth {
            Some(b) => integer_in(
                origin,
                "sensor.bit_depth",
                b,
                *BIT_DEPTHS.start() as i64..=*BIT_DEPTHS.end() as i64,
            )? as u32,
            None => DEFAULT_BIT_DEPTH,
        };
        let max_code = (1i64 << bit_depth) - 1;
        let black = match self.black_level {
            Some(b) => integer_in(origin, "sensor.black_level", b, 0..=max_code)?,
            None => 0,
        };
        let white = match self.white_level {
            Some(w) => integer_in(origin, "sensor.white_level", w, 0..=max_code)?,
            None => max_code,
        };
        if black >= white {
            return Err(CalibrationError::toml(
                origin,
                "sensor.black_level",
                format!("black_level {black} must be below white_level {white}"),
            ));
        }
        let a = match &self.a {
            Some(v) => matrix::<4, 4>(origin, "sensor.a", v)?,
            None => {
                return Err(CalibrationError::toml(
                    origin,
                    "sensor.a",
                    "missing: a [sensor] section needs its 4x4 RGBP -> LMSR matrix",
                ))
            }
        };
        let response = match &self.response {
            Some(v) => response(origin, v, max_code as f64)?,
            None => Response::Linear,
        };
        let scale = positive(origin, "sensor.scale", self.scale.unwrap_or(1.0))?;
        Ok(SensorCalibration {
            name: self.name.unwrap_or_default(),
            cfa,
            bit_depth,
            black_level: black as u16,
            white_level: white as u16,
            response,
            a,
            scale,
        })
    }
}

impl RawDisplay {
    fn validate(self, origin: &str) -> Result<DisplayCalibration, CalibrationError> {
        let m = match &self.m {
            Some(v) => matrix::<3, 4>(origin, "display.m", v)?,
            None => {
                return Err(CalibrationError::toml(
                    origin,
                    "display.m",
                    "missing: a [display] section needs its 3x4 LMSR -> RGB matrix",
                ))
            }
        };
        let transfer = match (self.transfer.as_deref().unwrap_or("srgb"), self.gamma) {
            ("srgb", None) => TransferFunction::Srgb,
            ("linear", None) => TransferFunction::Linear,
            ("gamma", Some(g)) => {
                let g = finite(origin, "display.gamma", g)?;
                if !GAMMA_RANGE.contains(&g) {
                    return Err(CalibrationError::toml(
                        origin,
                        "display.gamma",
                        format!(
                            "{g} is outside {}..={}",
                            GAMMA_RANGE.start(),
                            GAMMA_RANGE.end()
                        ),
                    ));
                }
                TransferFunction::Gamma(g)
            }
            ("gamma", None) => {
                return Err(CalibrationError::toml(
                    origin,
                    "display.gamma",
                    "missing: transfer = \"gamma\" needs gamma = <exponent>",
                ))
            }
            ("srgb" | "linear", Some(_)) => {
                return Err(CalibrationError::toml(
                    origin,
                    "display.gamma",
                    "only allowed with transfer = \"gamma\"",
                ))
            }
            (other, _) => {
                return Err(CalibrationError::toml(
                    origin,
                    "display.transfer",
                    format!("expected \"srgb\", \"gamma\" or \"linear\", got {other:?}"),
                ))
            }
        };
        let peak = positive(
            origin,
            "display.peak_luminance",
            self.peak_luminance.unwrap_or(DEFAULT_PEAK_LUMINANCE),
        )?;
        Ok(DisplayCalibration {
            name: self.name.unwrap_or_default(),
            m,
            transfer,
            peak_luminance: peak,
        })
    }
}

impl RawViewer {
    fn validate(self, origin: &str) -> Result<ViewerCalibration, CalibrationError> {
        let name = self.pupil.as_deref().unwrap_or("pokorny-smith");
        let pupil = match (name, self.pupil_diameter_mm) {
            ("fixed", Some(d)) => {
                let d = finite(origin, "viewer.pupil_diameter_mm", d)?;
                if !PUPIL_RANGE_MM.contains(&d) {
                    return Err(CalibrationError::toml(
                        origin,
                        "viewer.pupil_diameter_mm",
                        format!(
                            "{d} mm is outside {}..={} mm",
                            PUPIL_RANGE_MM.start(),
                            PUPIL_RANGE_MM.end()
                        ),
                    ));
                }
                PupilModel::Fixed(d)
            }
            ("fixed", None) => {
                return Err(CalibrationError::toml(
                    origin,
                    "viewer.pupil_diameter_mm",
                    "missing: pupil = \"fixed\" needs pupil_diameter_mm",
                ))
            }
            (_, Some(_))
                if ["pokorny-smith", "moon-spencer", "de-groot-gebhard"].contains(&name) =>
            {
                return Err(CalibrationError::toml(
                    origin,
                    "viewer.pupil_diameter_mm",
                    "only allowed with pupil = \"fixed\"",
                ))
            }
            ("pokorny-smith", None) => PupilModel::PokornySmith,
            ("moon-spencer", None) => PupilModel::MoonSpencer,
            ("de-groot-gebhard", None) => PupilModel::DeGrootGebhard,
            (other, _) => {
                return Err(CalibrationError::toml(
                    origin,
                    "viewer.pupil",
                    format!(
                        "expected \"pokorny-smith\", \"moon-spencer\", \"de-groot-gebhard\" or \
                         \"fixed\", got {other:?}"
                    ),
                ))
            }
        };
        Ok(ViewerCalibration { pupil })
    }
}

/// Turns a toml/serde error into one naming the key: the key is found from the error's span
/// (the `key =` line it points into, or a line above it, and the `[section]` it is under).
fn map_toml_error(text: &str, origin: &str, e: &toml::de::Error) -> CalibrationError {
    let msg = e.message().trim().to_string();
    let Some(span) = e.span() else {
        return CalibrationError::toml(origin, "", msg);
    };
    let start = span.start.min(text.len());
    let line_no = text[..start].matches('\n').count() + 1;
    let lines: Vec<&str> = text.lines().collect();
    let idx = (line_no - 1).min(lines.len().saturating_sub(1));
    // Section: the last header at or above the error.
    let mut section = String::new();
    let mut key = String::new();
    for (i, line) in lines.iter().enumerate().take(idx + 1).rev() {
        let l = line.trim();
        if l.starts_with('[') {
            section = l.trim_matches(|c| c == '[' || c == ']').trim().to_string();
            if i == idx && key.is_empty() {
                // The error is at a header: an unknown table.
                let (parent, last) = match section.rsplit_once('.') {
                    Some((p, k)) => (p.to_string(), k.to_string()),
                    None => (String::new(), section.clone()),
                };
                section = parent;
                key = last;
            }
            break;
        }
        if key.is_empty() {
            if let Some((k, _)) = l.split_once('=') {
                let k = k.trim();
                if !k.is_empty()
                    && k.chars()
                        .all(|c| c.is_ascii_alphanumeric() || "_-.\"".contains(c))
                {
                    key = k.trim_matches('"').to_string();
                }
            }
        }
    }
    // serde's "unknown field `x`, expected one of ..." names the key itself.
    let detail = if let Some(rest) = msg.strip_prefix("unknown field `") {
        if let Some((field, tail)) = rest.split_once('`') {
            key = field.to_string();
            let expected = tail.trim_start_matches(", ").replace('`', "");
            format!("unknown key ({expected})")
        } else {
            msg.clone()
        }
    } else {
        format!("{msg} (line {line_no})")
    };
    let path = match (section.is_empty(), key.is_empty()) {
        (true, _) => key,
        (false, true) => section,
        (false, false) => format!("{section}.{key}"),
    };
    CalibrationError::toml(origin, path, detail)
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"
[sensor]
name = "test"
cfa = "SCF1WGWR"
bit_depth = 12
black_level = 64
white_level = 4000
a = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
scale = 2.5

[display]
m = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.5]]
transfer = "gamma"
gamma = 2.2
peak_luminance = 250

[viewer]
pupil = "fixed"
pupil_diameter_mm = 2.5
"#;

    fn err(text: &str) -> String {
        Calibration::from_toml_str(text, "calibration.toml")
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn shipped_default_is_the_papers_appendix_2() {
        let c = Calibration::default();
        // Appendix 2, first and last entries of A and M, copied from the paper.
        assert_eq!(c.sensor.a[0], [-0.1592, 0.5772, -2.2128, 1.7319]);
        assert_eq!(c.sensor.a[3], [2.2845, 4.1602, 3.4431, -2.5556]);
        assert_eq!(c.display.m[0], [0.65216, -0.75068, -0.03467, 0.19764]);
        assert_eq!(c.display.m[2], [0.06301, -0.19355, 0.35516, 0.31689]);
        assert_eq!(c.sensor.cfa, CfaTile::default());
        assert_eq!(c.sensor.response, Response::Linear);
        assert_eq!(c.display.transfer, TransferFunction::Srgb);
        assert_eq!(c.viewer.pupil, PupilModel::PokornySmith);
        // It round-trips through the writer.
        let again = Calibration::from_toml_str(&c.to_toml_string(), "rt.toml").unwrap();
        assert_eq!(again, c);
    }

    #[test]
    fn full_file_parses_with_every_key() {
        let c = Calibration::from_toml_str(GOOD, "calibration.toml").unwrap();
        assert_eq!(c.sensor.black_level, 64);
        assert_eq!(c.sensor.white_level, 4000);
        assert_eq!(c.sensor.scale, 2.5);
        assert_eq!(c.display.m[2][3], 0.5);
        assert_eq!(c.display.transfer, TransferFunction::Gamma(2.2));
        assert_eq!(c.display.peak_luminance, 250.0);
        assert_eq!(c.viewer.pupil, PupilModel::Fixed(2.5));
        assert_eq!(
            Calibration::from_toml_str(&c.to_toml_string(), "rt").unwrap(),
            c
        );
    }

    #[test]
    fn missing_sections_come_from_the_default() {
        let text = "[viewer]\npupil = \"moon-spencer\"\n";
        let c = Calibration::from_toml_str(text, "v.toml").unwrap();
        let d = Calibration::default();
        assert_eq!(c.sensor, d.sensor);
        assert_eq!(c.display, d.display);
        assert_eq!(c.viewer.pupil, PupilModel::MoonSpencer);
        // Defaults inside a section: white level from the bit depth.
        let c = Calibration::from_toml_str(
            "[sensor]\nbit_depth = 10\na = [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\n",
            "s.toml",
        )
        .unwrap();
        assert_eq!(
            (c.sensor.black_level, c.sensor.white_level, c.sensor.scale),
            (0, 1023, 1.0)
        );
    }

    #[test]
    fn wrong_matrix_shapes_name_the_key_and_shape() {
        let three_rows = GOOD.replace(
            "a = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]",
            "a = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]",
        );
        assert_eq!(
            err(&three_rows),
            "calibration.toml: sensor.a: expected 4 rows of 4 numbers, got 3 rows"
        );
        let short_row = GOOD.replace("[0, 0, 1, 0.5]", "[0, 0, 1]");
        assert_eq!(
            err(&short_row),
            "calibration.toml: display.m: expected 3 rows of 4 numbers, row 3 has 3 numbers"
        );
        let text_cell = GOOD.replace(
            "[0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]",
            "[0, \"x\", 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]",
        );
        assert_eq!(
            err(&text_cell),
            "calibration.toml: sensor.a: row 2, column 2: expected a number, got a string"
        );
        let missing = GOOD.replace(
            "a = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]",
            "",
        );
        assert!(err(&missing).starts_with("calibration.toml: sensor.a: missing"));
    }

    #[test]
    fn non_finite_numbers_are_rejected() {
        let nan = GOOD.replace("[0, 0, 0, 1]]", "[0, 0, nan, 1]]");
        assert_eq!(
            err(&nan),
            "calibration.toml: sensor.a: row 4, column 3: NaN is not a finite number"
        );
        let inf = GOOD.replace("scale = 2.5", "scale = inf");
        assert_eq!(
            err(&inf),
            "calibration.toml: sensor.scale: inf is not a finite number"
        );
        let neg = GOOD.replace("peak_luminance = 250", "peak_luminance = -1");
        assert_eq!(
            err(&neg),
            "calibration.toml: display.peak_luminance: must be positive, got -1"
        );
    }

    #[test]
    fn unknown_keys_and_sections_are_named() {
        let e = err(&GOOD.replace("scale = 2.5", "scale = 2.5\nexposure = 3"));
        assert!(
            e.starts_with("calibration.toml: sensor.exposure: unknown key (expected one of"),
            "{e}"
        );
        let e = err(&GOOD.replace("[viewer]", "[viewr]"));
        assert!(e.starts_with("calibration.toml: viewr: unknown key"), "{e}");
        let e = err(&GOOD.replace("gamma = 2.2", "gamma = 2.2\ngama = 2.4"));
        assert!(
            e.starts_with("calibration.toml: display.gama: unknown key"),
            "{e}"
        );
    }

    #[test]
    fn wrong_types_and_values_name_the_key() {
        let e = err(&GOOD.replace("bit_depth = 12", "bit_depth = \"twelve\""));
        assert!(
            e.starts_with("calibration.toml: sensor.bit_depth: invalid type"),
            "{e}"
        );
        let e = err(&GOOD.replace("bit_depth = 12", "bit_depth = 20"));
        assert_eq!(
            e,
            "calibration.toml: sensor.bit_depth: 20 is outside 8..=16"
        );
        let e = err(&GOOD.replace("black_level = 64", "black_level = 4000"));
        assert_eq!(
            e,
            "calibration.toml: sensor.black_level: black_level 4000 must be below white_level 4000"
        );
        let e = err(&GOOD.replace("white_level = 4000", "white_level = 5000"));
        assert_eq!(
            e,
            "calibration.toml: sensor.white_level: 5000 is outside 0..=4095"
        );
        let e = err(&GOOD.replace("SCF1WGWR", "SCF1XYZ"));
        assert!(
            e.starts_with("calibration.toml: sensor.cfa: CFA tile:"),
            "{e}"
        );
        let e = err(&GOOD.replace("\"gamma\"", "\"pq\""));
        assert_eq!(e, "calibration.toml: display.transfer: expected \"srgb\", \"gamma\" or \"linear\", got \"pq\"");
        let e = err(&GOOD.replace("\"fixed\"", "\"round\""));
        assert!(
            e.starts_with("calibration.toml: viewer.pupil: expected"),
            "{e}"
        );
        let e = err("[sensor\ncfa = 1");
        assert!(e.starts_with("calibration.toml: "), "{e}");
    }

    fn with_lut(lut: &str) -> String {
        GOOD.replace(
            "scale = 2.5\n",
            &format!("scale = 2.5\n\n[sensor.response]\n{lut}\n"),
        )
    }

    #[test]
    fn response_lut_parses_and_interpolates() {
        let text = with_lut("codes = [0, 100, 4095]\nr = [0, 50, 4000]\ng = [0, 100, 4095]\nb = [0, 100, 4095]\np = [0, 100, 4095]");
        let c = Calibration::from_toml_str(&text, "calibration.toml").unwrap();
        let Response::Lut(lut) = &c.sensor.response else {
            panic!("not a LUT")
        };
        assert_eq!(lut.eval(0, 50.0), 25.0);
        assert_eq!(lut.eval(0, 100.0), 50.0);
        assert_eq!(lut.eval(1, 5000.0), 4095.0);
        assert_eq!(lut.eval(1, -3.0), 0.0);
        assert_eq!(
            Calibration::from_toml_str(&c.to_toml_string(), "rt").unwrap(),
            c
        );
    }

    #[test]
    fn bad_response_luts_are_rejected() {
        let lut = "codes = [0, 100, 4095]\nr = [0, 50, 4000]\ng = [0, 100, 90]\nb = [0, 100, 4095]\np = [0, 100, 4095]";
        assert_eq!(
            err(&with_lut(lut)),
            "calibration.toml: sensor.response.g: not monotonic: 90 at code 4095 is below 100 at \
             code 100 (a response never decreases)"
        );
        let lut =
            "codes = [0, 100, 100]\nr = [0, 1, 2]\ng = [0, 1, 2]\nb = [0, 1, 2]\np = [0, 1, 2]";
        assert!(err(&with_lut(lut))
            .starts_with("calibration.toml: sensor.response.codes: codes must strictly increase"));
        let lut = "codes = [0, 100]\nr = [0, 1, 2]\ng = [0, 1]\nb = [0, 1]\np = [0, 1]";
        assert_eq!(
            err(&with_lut(lut)),
            "calibration.toml: sensor.response.r: has 3 entries, codes has 2"
        );
        let lut = "codes = [0, 100]\nr = [0, 1]\ng = [0, 1]\nb = [0, 1]";
        assert!(err(&with_lut(lut)).starts_with("calibration.toml: sensor.response.p: missing"));
        let lut = "codes = [0, 100]\nr = [0, 1]\ng = [0, 1]\nb = [0, 1]\np = [0, 1]\nw = [0, 1]";
        assert!(err(&with_lut(lut)).starts_with("calibration.toml: sensor.response.w: unknown key"));
        let lut = "codes = [0, 9000]\nr = [0, 1]\ng = [0, 1]\nb = [0, 1]\np = [0, nan]";
        assert!(err(&with_lut(lut)).contains("outside 0..=4095"));
        let e = err(&GOOD.replace("scale = 2.5", "scale = 2.5\nresponse = \"log\""));
        assert!(
            e.starts_with("calibration.toml: sensor.response: expected \"linear\""),
            "{e}"
        );
    }

    #[test]
    fn pupil_models_give_documented_diameters() {
        // Pokorny & Smith at 1000 cd/m^2: 5 - 3 tanh(1.2) = 2.4990 mm (model.md's 2.5 mm case).
        assert!((PupilModel::PokornySmith.diameter_mm(1000.0) - 2.499_0).abs() < 1e-4);
        // Moon & Spencer at 0.1 cd/m^2: 4.9 - 3 tanh(0) = 4.9 mm.
        assert!((PupilModel::MoonSpencer.diameter_mm(0.1) - 4.9).abs() < 1e-12);
        // de Groot & Gebhard at 10^-8.6 cd/m^2: 10^0.8558 = 7.174 mm.
        assert!(
            (PupilModel::DeGrootGebhard.diameter_mm(10f64.powf(-8.6).max(1e-8)) - 7.17).abs()
                < 0.05
        );
        let a = PupilModel::Fixed(2.0).area_mm2(1.0);
        assert!((a - std::f64::consts::PI).abs() < 1e-12);
        // Darker means a wider pupil in every model.
        for p in [
            PupilModel::PokornySmith,
            PupilModel::MoonSpencer,
            PupilModel::DeGrootGebhard,
        ] {
            assert!(
                p.diameter_mm(1e-4) > p.diameter_mm(1.0) && p.diameter_mm(1.0) > p.diameter_mm(1e4)
            );
        }
    }
}

#[cfg(test)]
mod file_tests {
    use super::*;

    #[test]
    fn shipped_files_load_from_disk_and_combine() {
        let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/data");
        let kodak = PartialCalibration::load(format!("{dir}/kodak-truesense.toml")).unwrap();
        let apple = PartialCalibration::load(format!("{dir}/apple-cinema-hd.toml")).unwrap();
        assert!(kodak.display.is_none() && apple.sensor.is_none());
        assert_eq!(kodak.or(apple).complete(), Calibration::default());
        // A sensor-only file is a full calibration with the default display.
        let sim = Calibration::load(format!("{dir}/simulated-rgbp.toml")).unwrap();
        assert_eq!(sim.display, Calibration::default().display);
        assert_eq!(sim.sensor.black_level, 64);
        let e = Calibration::load(format!("{dir}/no-such.toml")).unwrap_err();
        assert!(matches!(e, CalibrationError::Io { .. }));
        assert!(e.to_string().contains("no-such.toml: "), "{e}");
    }

    #[test]
    fn syntax_errors_say_where() {
        let e = Calibration::from_toml_str("[sensor]\ncfa = \"SCF1WGWR\n", "c.toml").unwrap_err();
        let s = e.to_string();
        println!("{s}");
        assert!(
            s.starts_with("c.toml: sensor.cfa: ") && s.contains("line 2"),
            "{s}"
        );
    }
}
