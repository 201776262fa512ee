//! The virtual RGBP camera: a [`FrameSource`] that films a spectral scene through the simulated
//! sensor of `mesopic-calibration` ([`SimulatedSensor`]).
//!
//! - The scene ([`scene`]) is rendered once per light into electron-rate planes; a frame is the
//!   sum of the planes weighted by each light's luminance at the frame's time ([`scenario`]),
//!   plus the people walking by, shifted by the camera's motion.
//! - Per pixel: dark current, Gaussian shot + read noise (variance = electrons + read noise^2,
//!   as [`SimulatedSensor::dn_sigma`]), the full well, analogue gain, the black level, rounding
//!   to the sensor's 12 bits, clipping at white, optional salt-and-pepper pixels.
//! - Exposure: a fixed bracket, or `auto`, an oracle that reads the scene's known luminance
//!   (this is a test fixture standing in for the live exposure controller of the backend issue):
//!   the shortest exposure keeps the brightest point at 80% of the full well, the longest lifts
//!   the 5th-percentile shadows to [`SHADOW_TARGET_E`] electrons, at most 8x apart, on a
//!   1/3-stop ladder.
//! - Deterministic: the noise of row `y` of frame `n` comes from a stream seeded by (seed, n,
//!   y), so clips are identical for a seed whatever the thread count.
//!
//! Scene time of frame `n` is `start + n * time_scale / fps` seconds; the sensor timestamps are
//! scene time (a timelapse camera's clock), so adaptation downstream runs over real time.

pub mod font;
pub mod noise;
pub mod scenario;
pub mod scene;

use crate::recording::schema::{SceneTruth, MAX_LIGHTS};
use crate::source::{
    BracketEntry, BracketSchedule, ErrorKind, ErrorType, FrameFormat, FrameInfo, FrameSource,
    RawFrameBuf, SourceError, StreamStats,
};
use mesopic_calibration::SimulatedSensor;
use mesopic_pipeline::FrameMeta;
use noise::{NormalTable, SplitMix64, TABLE_BITS};
use rayon::prelude::*;
use scenario::{Scenario, ScenarioSpec, Shape, Walker};
use scene::{Layout, Planes};

/// Normal deviates drawn from one 64-bit random word (5 x 12 bits).
const NORMALS_PER_WORD: usize = (64 / TABLE_BITS) as usize;
/// Seed offset of the salt-and-pepper stream (any constant unlike the noise stream's).
const SALT_STREAM: u64 = 0x5A17_9E99_E4D0_0001;
/// Most people walking through a scene.
pub const MAX_WALKERS: usize = 4;
/// Parts of a walker: two legs, torso, head.
const WALKER_PARTS: usize = 4;
/// Electrons the auto bracket's longest exposure gives the 5th-percentile shadows: shot-noise
/// SNR 20, well above the 12 e- read noise.
pub const SHADOW_TARGET_E: f64 = 400.0;
/// Fraction of the full well the auto bracket's shortest exposure gives the brightest point.
const PEAK_FILL: f64 = 0.8;
/// Ratio between neighbouring auto exposures: 3 stops, so merged frames overlap by ~9 stops of
/// the sensor's ~10.
const AUTO_STEP: f64 = 8.0;
/// Most exposures of the auto bracket.
const AUTO_MAX_EXPOSURES: usize = 4;
/// Shortest exposure the sensor can do, seconds (interline CCD electronic shutter).
pub const MIN_EXPOSURE_S: f64 = 10e-6;
/// Longest exposure as a fraction of the frame interval (readout needs the rest).
const MAX_EXPOSURE_FRACTION: f64 = 0.9;
/// Highest analogue gain of the auto bracket (16x = 4 stops, typical of CCD cameras).
const MAX_AUTO_GAIN: f64 = 16.0;
/// Smallest size: one 4x4 CFA tile is 4; 16 leaves room for the demosaic kernels.
const MIN_SIZE: usize = 16;
/// Largest size accepted: beyond 16k a typo is likelier than a sensor.
const MAX_SIZE: usize = 16384;

/// How the camera moves.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CameraMotion {
    /// Tripod.
    None,
    /// Hand-held shake: smooth pseudo-random offsets up to this many pixels.
    Shake {
        /// Largest offset, pixels.
        amplitude_px: f64,
    },
    /// A slow pan back and forth.
    Pan {
        /// Largest offset, pixels.
        amplitude_px: f64,
        /// Seconds per back-and-forth.
        period_s: f64,
    },
}

impl CameraMotion {
    /// Parses `none`, `shake`, `shake:PX`, `pan`, `pan:PX`.
    pub fn parse(text: &str) -> Result<CameraMotion, String> {
        let (kind, arg) = match text.split_once(':') {
            Some((k, a)) => (k, Some(a)),
            None => (text, None),
        };
        let px = |default: f64| -> Result<f64, String> {
            match arg {
                None => Ok(default),
                Some(a) => match a.parse::<f64>() {
                    Ok(v) if v.is_finite() && (0.0..=256.0).contains(&v) => Ok(v),
                    _ => Err(format!(
                        "camera motion {text:?}: amplitude {a:?} must be 0 to 256 pixels"
                    )),
                },
            }
        };
        match kind {
            "none" => Ok(CameraMotion::None),
            // A steady hand: a few pixels.
            "shake" => Ok(CameraMotion::Shake {
                amplitude_px: px(4.0)?,
            }),
            // A slow pan over 20 s.
            "pan" => Ok(CameraMotion::Pan {
                amplitude_px: px(48.0)?,
                period_s: 20.0,
            }),
            _ => Err(format!(
                "camera motion {text:?}: expected none, shake[:PX] or pan[:PX]"
            )),
        }
    }

    fn amplitude(&self) -> f64 {
        match *self {
            CameraMotion::None => 0.0,
            CameraMotion::Shake { amplitude_px } | CameraMotion::Pan { amplitude_px, .. } => {
                amplitude_px
            }
        }
    }

    /// The integer pixel offset at scene time `t` (phases from the seed).
    fn offset(&self, t: f64, seed: u64) -> (i64, i64) {
        match *self {
            CameraMotion::None => (0, 0),
            CameraMotion::Shake { amplitude_px } => {
                let mut r = SplitMix64::new(seed ^ 0x5EED);
                let ph: [f64; 4] = std::array::from_fn(|_| r.next_f64() * std::f64::consts::TAU);
                let tau = std::f64::consts::TAU;
                // Two incommensurate tremor frequencies per axis (0.7 and 1.9 Hz).
                let dx = 0.6 * (tau * 0.7 * t + ph[0]).sin() + 0.4 * (tau * 1.9 * t + ph[1]).sin();
                let dy = 0.6 * (tau * 0.6 * t + ph[2]).sin() + 0.4 * (tau * 1.7 * t + ph[3]).sin();
                (
                    (amplitude_px * dx).round() as i64,
                    (amplitude_px * dy).round() as i64,
                )
            }
            CameraMotion::Pan {
                amplitude_px,
                period_s,
            } => (
                (amplitude_px * (std::f64::consts::TAU * t / period_s).sin()).round() as i64,
                0,
            ),
        }
    }
}

/// Exposure control of the virtual camera.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ExposureMode {
    /// The oracle auto bracket (see the module docs).
    Auto,
    /// A fixed bracket.
    Fixed(BracketSchedule),
}

/// Everything the virtual camera needs.
#[derive(Debug, Clone, PartialEq)]
pub struct VirtualCameraConfig {
    /// The scene and its story.
    pub scenario: Scenario,
    /// Sensor width, photosites (a multiple of 4, at least 16).
    pub width: usize,
    /// Sensor height.
    pub height: usize,
    /// Frames per second of the clip.
    pub fps: f64,
    /// Scene seconds per clip second (1 = real time; 60 = a timelapse).
    pub time_scale: f64,
    /// Scene time of the first frame, s.
    pub start_s: f64,
    /// Noise seed.
    pub seed: u64,
    /// Exposure control.
    pub exposure: ExposureMode,
    /// Fraction of pixels stuck at 0 or white in each frame (0 = none).
    pub salt_and_pepper: f64,
    /// Camera motion.
    pub motion: CameraMotion,
    /// The sensor (curves, optics, noise, levels).
    pub sensor: SimulatedSensor,
}

impl VirtualCameraConfig {
    /// The defaults of `mesopic simulate` for a scenario: 1320x736 (the Bobcat IGV-B1320T's
    /// 4x4-aligned size), 10 fps, the scenario's time scale, auto exposure, seed 1.
    pub fn new(scenario: Scenario) -> VirtualCameraConfig {
        VirtualCameraConfig {
            scenario,
            width: 1320,
            height: 736,
            fps: 10.0,
            time_scale: scenario.default_time_scale(),
            start_s: 0.0,
            seed: 1,
            exposure: ExposureMode::Auto,
            salt_and_pepper: 0.0,
            motion: CameraMotion::None,
            sensor: SimulatedSensor::default(),
        }
    }

    /// Scene seconds between frames.
    pub fn interval_s(&self) -> f64 {
        self.time_scale / self.fps
    }

    /// Longest exposure that fits a frame interval.
    pub fn max_exposure_s(&self) -> f64 {
        MAX_EXPOSURE_FRACTION * self.interval_s()
    }

    /// Checks every field; the message names the field and what was expected.
    pub fn validate(&self) -> Result<(), String> {
        for (name, v) in [("width", self.width), ("height", self.height)] {
            if !(MIN_SIZE..=MAX_SIZE).contains(&v) || v % 4 != 0 {
                return Err(format!(
                    "{name} {v}: expected a multiple of 4 (the CFA tile) from {MIN_SIZE} to {MAX_SIZE}"
                ));
            }
        }
        if !(self.fps.is_finite() && self.fps > 0.0 && self.fps <= 1000.0) {
            return Err(format!(
                "fps {}: expected more than 0, at most 1000",
                self.fps
            ));
        }
        if !(self.time_scale.is_finite() && self.time_scale > 0.0 && self.time_scale <= 1e5) {
            return Err(format!(
                "time scale {}: expected a positive factor up to 1e5",
                self.time_scale
            ));
        }
        if !(self.start_s.is_finite() && self.start_s >= 0.0) {
            return Err(format!("start {}: expected seconds >= 0", self.start_s));
        }
        if !(0.0..0.5).contains(&self.salt_and_pepper) {
            return Err(format!(
                "salt-and-pepper fraction {}: expected 0 to 0.5",
                self.salt_and_pepper
            ));
        }
        if let ExposureMode::Fixed(b) = &self.exposure {
            for e in b.entries() {
                if e.exposure_s > self.max_exposure_s() + 1e-12 {
                    return Err(format!(
                        "exposure {} s is longer than {:.4} s, 90% of the frame interval {:.4} s \
                         (time scale {} / fps {})",
                        e.exposure_s,
                        self.max_exposure_s(),
                        self.interval_s(),
                        self.time_scale,
                        self.fps
                    ));
                }
                if e.exposure_s < MIN_EXPOSURE_S {
                    return Err(format!(
                        "exposure {} s is shorter than the sensor's {MIN_EXPOSURE_S} s",
                        e.exposure_s
                    ));
                }
            }
        }
        if self.scenario.build(1.0).walkers.len() > MAX_WALKERS {
            return Err(format!("more than {MAX_WALKERS} walkers"));
        }
        Ok(())
    }
}

/// A walker's shapes and per-part rates for one frame.
#[derive(Debug, Clone, Copy, Default)]
struct WalkerFrame {
    parts: [Option<Shape>; WALKER_PARTS],
    /// e/s per channel of each part (lights and falloff applied).
    rates: [[f32; 4]; WALKER_PARTS],
}

/// The virtual camera. See the module docs.
pub struct VirtualCamera {
    config: VirtualCameraConfig,
    spec: ScenarioSpec,
    planes: Planes,
    /// Per-light rate maps read per frame: without camera motion one mosaiced map per light
    /// (`maps[k]`, the rate of each photosite's own channel, W*H); with motion four channel
    /// maps per light (`maps[k * 4 + c]`, scene size), since the channel of a scene point then
    /// changes with the offset. Planar, so a light that is off costs no memory traffic.
    maps: Vec<Vec<f32>>,
    margin: usize,
    table: NormalTable,
    scratch: Vec<f32>,
    zscratch: Vec<f32>,
    format: FrameFormat,
    frame: u64,
    bracket: BracketSchedule,
    bracket_pos: usize,
    gain_override: Option<f64>,
    stats: StreamStats,
    truth: SceneTruth,
}

impl VirtualCamera {
    /// Renders the scene's planes (the one expensive step, ~1 s at 1320x736 with four lights)
    /// and prepares every buffer.
    pub fn new(config: VirtualCameraConfig) -> Result<VirtualCamera, SourceError> {
        config
            .validate()
            .map_err(|m| SourceError::new(ErrorKind::Other, m))?;
        let aspect = config.width as f64 / config.height as f64;
        let spec = config.scenario.build(aspect);
        if spec.lights.len() > MAX_LIGHTS {
            return Err(SourceError::new(
                ErrorKind::Other,
                format!("more than {MAX_LIGHTS} lights"),
            ));
        }
        let layout = Layout::new(aspect, &spec);
        let margin = config.motion.amplitude().ceil() as usize + 1;
        let margin = if config.motion == CameraMotion::None {
            0
        } else {
            margin
        };
        let mut planes = scene::render_planes(
            &spec,
            &layout,
            &config.sensor,
            config.width + 2 * margin,
            config.height + 2 * margin,
            margin,
            config.height,
        );
        let maps = light_maps(
            &mut planes,
            &config.sensor.cfa,
            margin,
            config.width,
            config.height,
        );
        let s = &config.sensor;
        let format = FrameFormat {
            width: config.width,
            height: config.height,
            bit_depth: s.bit_depth as u8,
            black_level: s.black_level,
            white_level: s.white_level,
            cfa: s.cfa,
        };
        format
            .validate()
            .map_err(|e| SourceError::new(ErrorKind::Other, format!("sensor: {e}")))?;
        let bracket = match config.exposure {
            ExposureMode::Fixed(b) => b,
            ExposureMode::Auto => BracketSchedule::single(1e-3, 1.0).expect("valid"),
        };
        let mut cam = VirtualCamera {
            scratch: vec![0.0; config.width * config.height],
            zscratch: vec![0.0; config.width * config.height],
            config,
            spec,
            planes,
            maps,
            margin,
            table: NormalTable::new(),
            format,
            frame: 0,
            bracket,
            bracket_pos: 0,
            gain_override: None,
            stats: StreamStats::default(),
            truth: SceneTruth {
                timestamp_ns: 0,
                sequence: 0,
                scene_time_s: 0.0,
                white_cd_m2: 0.0,
                white_scotopic_cd_m2: 0.0,
                lights: [("", 0.0); MAX_LIGHTS],
                n_lights: 0,
            },
        };
        if cam.config.exposure == ExposureMode::Auto {
            cam.bracket = cam.auto_bracket(cam.config.start_s);
        }
        Ok(cam)
    }

    /// The configuration.
    pub fn config(&self) -> &VirtualCameraConfig {
        &self.config
    }

    /// The scenario's lights, emitters and walkers.
    pub fn spec(&self) -> &ScenarioSpec {
        &self.spec
    }

    /// Scene time of the next frame, s.
    pub fn next_time_s(&self) -> f64 {
        self.config.start_s + self.frame as f64 * self.config.interval_s()
    }

    /// Ground truth of the last frame delivered.
    pub fn truth(&self) -> &SceneTruth {
        &self.truth
    }

    /// The bracket the next frames use.
    pub fn bracket(&self) -> &BracketSchedule {
        &self.bracket
    }

    /// The white luminance of light `k` at scene time `t`.
    fn light_at(&self, k: usize, t: f64) -> f64 {
        self.spec.lights[k].timeline.at(t)
    }

    /// The oracle auto bracket at scene time `t` (see the module docs).
    pub fn auto_bracket(&self, t: f64) -> BracketSchedule {
        let s = &self.config.sensor;
        let (mut peak, mut shadow) = (s.dark_current_e_per_s, s.dark_current_e_per_s);
        for k in 0..self.planes.lights {
            let l = self.light_at(k, t);
            peak += l * self.planes.peak_p[k];
            shadow += l * self.planes.shadow_p[k];
        }
        let max_t = self.config.max_exposure_s().max(MIN_EXPOSURE_S);
        let short = (PEAK_FILL * s.full_well_e / peak).clamp(MIN_EXPOSURE_S, max_t);
        let wanted_long = SHADOW_TARGET_E / shadow;
        let long = wanted_long.clamp(short, max_t);
        let ratio = long / short;
        let n = if ratio < 1.5 {
            1
        } else {
            (1 + (ratio.ln() / AUTO_STEP.ln()).ceil() as usize).min(AUTO_MAX_EXPOSURES)
        };
        // Snap to the 1/3-stop ladder 1 us * 2^(k/3), never above the longest allowed.
        let snap = |e: f64| {
            let k = (3.0 * (e / 1e-6).log2()).round();
            let mut v = 1e-6 * 2f64.powf(k / 3.0);
            if v > max_t {
                v = 1e-6 * 2f64.powf((k - 1.0) / 3.0);
            }
            v.max(MIN_EXPOSURE_S)
        };
        // Gain only for the longest exposure, when even the longest allowed is too short:
        // a power of two up to 16x.
        let gain = if wanted_long > max_t {
            let g = (wanted_long / max_t).clamp(1.0, MAX_AUTO_GAIN);
            2f64.powf(g.log2().floor())
        } else {
            1.0
        };
        let mut entries = [BracketEntry {
            exposure_s: short,
            gain: 1.0,
        }; AUTO_MAX_EXPOSURES];
        for (i, e) in entries.iter_mut().enumerate().take(n) {
            let f = if n == 1 {
                0.0
            } else {
                i as f64 / (n - 1) as f64
            };
            e.exposure_s = snap(short * ratio.powf(f));
            e.gain = if i + 1 == n { gain } else { 1.0 };
            if let Some(g) = self.gain_override {
                e.gain = g;
            }
        }
        BracketSchedule::new(&entries[..n]).expect("auto bracket entries are valid")
    }

    #[allow(clippy::needless_range_loop)] // k indexes lights in several parallel tables
    fn walker_frame(&self, w: &Walker, t: f64, intens: &[f64; MAX_LIGHTS]) -> WalkerFrame {
        let a = self.config.width as f64 / self.config.height as f64;
        let span = a + 0.8;
        let x = -0.4 + (w.x0 + 0.4 + w.speed * t).rem_euclid(span);
        let h = w.height;
        let phase = std::f64::consts::PI * w.cadence * t;
        let swing = 0.18 * h * phase.sin();
        let bob = 0.015 * h * phase.cos().abs();
        let g = w.ground;
        let hip = g - 0.47 * h + bob;
        let parts = [
            Some(Shape::Bar {
                x_top: x - 0.05 * h,
                y_top: hip,
                x_bottom: x - 0.05 * h + swing,
                y_bottom: g,
                half_width: 0.045 * h,
            }),
            Some(Shape::Bar {
                x_top: x + 0.05 * h,
                y_top: hip,
                x_bottom: x + 0.05 * h - swing,
                y_bottom: g,
                half_width: 0.045 * h,
            }),
            Some(Shape::Rect {
                x0: x - 0.12 * h,
                y0: g - 0.82 * h + bob,
                x1: x + 0.12 * h,
                y1: hip + 0.02 * h,
            }),
            Some(Shape::Ellipse {
                cx: x,
                cy: g - 0.92 * h + bob,
                rx: 0.065 * h,
                ry: 0.08 * h,
            }),
        ];
        let patch = [w.patches[2], w.patches[2], w.patches[1], w.patches[0]];
        let mut rates = [[0f32; 4]; WALKER_PARTS];
        for (j, r) in rates.iter_mut().enumerate() {
            let m = scene::CC_FIRST + patch[j];
            for c in 0..4 {
                let mut v = 0.0;
                for k in 0..self.planes.lights {
                    let f = self.spec.lights[k].falloff.at(x, g - 0.5 * h);
                    v += intens[k] * f * self.planes.rates[k][m][c];
                }
                r[c] = v as f32;
            }
        }
        WalkerFrame { parts, rates }
    }

    /// Renders frame `index` at scene time `t` with `entry` into `out` (width*height samples).
    #[allow(clippy::needless_range_loop)] // k indexes lights in several parallel tables
    fn render(&mut self, t: f64, entry: BracketEntry, index: u64, out: &mut [u16]) {
        let cfg = &self.config;
        let (w, h) = (cfg.width, cfg.height);
        let nl = self.planes.lights;
        let mut intens = [0f64; MAX_LIGHTS];
        let mut active = [0usize; MAX_LIGHTS];
        let mut weights = [0f32; MAX_LIGHTS];
        let mut n_active = 0;
        for k in 0..nl {
            intens[k] = self.spec.lights[k].timeline.at(t);
            if intens[k] > 0.0 {
                active[n_active] = k;
                weights[n_active] = intens[k] as f32;
                n_active += 1;
            }
        }
        let mut walkers = [WalkerFrame::default(); MAX_WALKERS];
        let n_walkers = self.spec.walkers.len().min(MAX_WALKERS);
        for (i, wk) in self.spec.walkers.iter().take(MAX_WALKERS).enumerate() {
            walkers[i] = self.walker_frame(wk, t, &intens);
        }
        let (dx, dy) = cfg.motion.offset(t, cfg.seed);
        let m = self.margin as i64;
        let (ox, oy) = (
            (m + dx).clamp(0, 2 * m) as usize,
            (m + dy).clamp(0, 2 * m) as usize,
        );
        let s = &cfg.sensor;
        let dark = s.dark_current_e_per_s as f32;
        let texp = entry.exposure_s as f32;
        let fw = s.full_well_e as f32;
        let rn2 = (s.read_noise_e * s.read_noise_e) as f32;
        let k_dn = (entry.gain / s.e_per_dn) as f32;
        let black = f32::from(s.black_level);
        let white = f32::from(s.white_level);
        let white_u16 = s.white_level;
        // Salt-and-pepper: a 31-bit uniform below this threshold.
        let sp = (cfg.salt_and_pepper * f64::from(1u32 << 31)) as u32;
        let seed = cfg.seed;
        let tile = s.cfa;
        let tmask = tile.size() - 1;
        let maps = &self.maps;
        let pw = self.planes.width;
        let mosaiced = self.margin == 0;
        let table = &self.table;
        let hf = h as f64;
        out.par_chunks_mut(w)
            .zip(self.scratch.par_chunks_mut(w))
            .zip(self.zscratch.par_chunks_mut(w))
            .enumerate()
            .for_each(|(y, ((orow, srow), zrow))| {
                // Mean electron rates from the light maps.
                let mut chans = [0usize; 4];
                for (x, c) in chans.iter_mut().enumerate().take(tmask + 1) {
                    *c = tile.channel_at(x, y).index();
                }
                srow.fill(0.0);
                for i in 0..n_active {
                    let (k, wk) = (active[i], weights[i]);
                    if mosaiced {
                        let m = &maps[k][y * w..(y + 1) * w];
                        for (r, &v) in srow.iter_mut().zip(m) {
                            *r += wk * v;
                        }
                    } else {
                        let at = (y + oy) * pw + ox;
                        let rows: [&[f32]; 4] =
                            std::array::from_fn(|c| &maps[k * 4 + c][at..at + w]);
                        for (x, r) in srow.iter_mut().enumerate() {
                            *r += wk * rows[chans[x & tmask]][x];
                        }
                    }
                }
                // People in front of the scene (scene coordinates of this row's centre).
                let sy = (y as f64 + dy as f64 + 0.5) / hf;
                for wf in &walkers[..n_walkers] {
                    for (j, part) in wf.parts.iter().enumerate() {
                        let Some((a, b)) = part.and_then(|p| p.span(sy)) else {
                            continue;
                        };
                        let x0 = (a * hf - dx as f64 - 0.5).ceil().max(0.0) as usize;
                        let x1 = ((b * hf - dx as f64 - 0.5).ceil().max(0.0) as usize).min(w);
                        for x in x0..x1 {
                            srow[x] = wf.rates[j][chans[x & tmask]];
                        }
                    }
                }
                // Normal deviates: one random word feeds NORMALS_PER_WORD pixels (12 bits
                // each). A scalar loop (table lookups), so that the arithmetic below is a
                // plain loop over slices the compiler vectorises.
                let mut rng = SplitMix64::for_row(seed, index, y as u64);
                for chunk in zrow.chunks_mut(NORMALS_PER_WORD) {
                    let mut bits = rng.next_u64();
                    for z in chunk {
                        *z = table.pick(bits);
                        bits >>= TABLE_BITS;
                    }
                }
                // Electrons, noise, full well, gain, black level, rounding, white clip.
                for ((o, &rate), &z) in orow.iter_mut().zip(srow.iter()).zip(zrow.iter()) {
                    let e = (rate + dark) * texp;
                    let noisy = (e + z * (e + rn2).sqrt()).min(fw);
                    // Round half up by truncation: the value is clamped to >= 0 first.
                    let dn = ((black + noisy * k_dn).clamp(0.0, white) + 0.5) as u16;
                    // A mean at the full well reads white whatever the noise (saturation).
                    *o = if e >= fw { white_u16 } else { dn };
                }
                // Salt and pepper, from a stream of its own.
                if sp > 0 {
                    let mut rng = SplitMix64::for_row(seed ^ SALT_STREAM, index, y as u64);
                    for o in orow.iter_mut() {
                        let bits = rng.next_u64();
                        if (bits as u32 & 0x7FFF_FFFF) < sp {
                            *o = if bits >> 63 == 1 { white_u16 } else { 0 };
                        }
                    }
                }
            });
        // Ground truth.
        let mut truth = SceneTruth {
            timestamp_ns: 0,
            sequence: index,
            scene_time_s: t,
            white_cd_m2: 0.0,
            white_scotopic_cd_m2: 0.0,
            lights: [("", 0.0); MAX_LIGHTS],
            n_lights: nl,
        };
        for k in 0..nl {
            truth.lights[k] = (self.spec.lights[k].name, intens[k]);
            truth.white_cd_m2 += intens[k];
            truth.white_scotopic_cd_m2 += intens[k] * self.planes.scotopic_ratio[k];
        }
        self.truth = truth;
    }
}

/// Converts the interleaved planes into the per-light maps the frame loop reads (see
/// `VirtualCamera::maps`) and frees the interleaved copy.
fn light_maps(
    planes: &mut Planes,
    cfa: &mesopic_pipeline::CfaTile,
    margin: usize,
    width: usize,
    height: usize,
) -> Vec<Vec<f32>> {
    let nl = planes.lights;
    let data = std::mem::take(&mut planes.data);
    let pw = planes.width;
    if margin == 0 {
        (0..nl)
            .map(|k| {
                let mut m = vec![0f32; width * height];
                for y in 0..height {
                    for x in 0..width {
                        let c = cfa.channel_at(x, y).index();
                        m[y * width + x] = data[((y * pw + x) * nl + k) * 4 + c];
                    }
                }
                m
            })
            .collect()
    } else {
        (0..nl * 4)
            .map(|kc| {
                let (k, c) = (kc / 4, kc % 4);
                data.chunks_exact(nl * 4).map(|px| px[k * 4 + c]).collect()
            })
            .collect()
    }
}

impl ErrorType for VirtualCamera {
    type Error = SourceError;
}

impl FrameSource for VirtualCamera {
    fn format(&self) -> FrameFormat {
        self.format
    }

    fn next_frame(&mut self, buf: &mut RawFrameBuf) -> Result<FrameInfo, SourceError> {
        buf.check_fits(&self.format)?;
        let t = self.next_time_s();
        if self.bracket_pos >= self.bracket.len() {
            self.bracket_pos = 0;
        }
        if self.bracket_pos == 0 && self.config.exposure == ExposureMode::Auto {
            self.bracket = self.auto_bracket(t);
        }
        let pos = self.bracket_pos;
        let entry = self.bracket.entries()[pos];
        let index = self.frame;
        self.render(t, entry, index, buf.data_mut());
        buf.set_frame_fields(self.format, pos as u8)?;
        let meta = FrameMeta {
            sequence: index,
            timestamp_ns: (t * 1e9).round() as u64,
            exposure_s: entry.exposure_s,
            analogue_gain: entry.gain,
        };
        self.truth.timestamp_ns = meta.timestamp_ns;
        self.frame += 1;
        self.bracket_pos += 1;
        self.stats.count_frame(index);
        Ok(FrameInfo {
            meta,
            bracket_index: pos as u8,
            bracket_count: self.bracket.len() as u8,
        })
    }

    fn set_exposure(&mut self, exposure_s: f64) -> Result<(), SourceError> {
        let gain = self.gain_override.unwrap_or(1.0);
        self.set_bracket(&BracketSchedule::single(exposure_s, gain)?)
    }

    fn set_gain(&mut self, gain: f64) -> Result<(), SourceError> {
        if !(gain.is_finite() && gain > 0.0) {
            return Err(SourceError::new(
                ErrorKind::Other,
                format!("gain {gain}; expected a positive factor"),
            ));
        }
        self.gain_override = Some(gain);
        let mut e: Vec<BracketEntry> = self.bracket.entries().to_vec();
        e.iter_mut().for_each(|e| e.gain = gain);
        self.bracket = BracketSchedule::new(&e)?;
        if let ExposureMode::Fixed(_) = self.config.exposure {
            self.config.exposure = ExposureMode::Fixed(self.bracket);
        }
        Ok(())
    }

    fn set_bracket(&mut self, schedule: &BracketSchedule) -> Result<(), SourceError> {
        let mut cfg = self.config.clone();
        cfg.exposure = ExposureMode::Fixed(*schedule);
        cfg.validate()
            .map_err(|m| SourceError::new(ErrorKind::Other, m))?;
        self.config.exposure = cfg.exposure;
        self.bracket = *schedule;
        self.bracket_pos = 0;
        Ok(())
    }

    fn stats(&self) -> StreamStats {
        self.stats
    }
}
