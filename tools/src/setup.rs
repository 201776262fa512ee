//! Shared set-up of the commands that run the pipeline (`still`, `process`, `run`): the
//! calibration's sensor, display and viewer turned into the pipeline's plain structs, the
//! viewer's start state parsed from the command line, the [`Engine`] that feeds a stream of raw
//! frames through one [`Pipeline`] (two with `--side-by-side`) into one RGB8 buffer, and the
//! terminal progress line.
//!
//! Nothing here is on the per-frame path except [`Engine::process`], which allocates nothing
//! in steady state (the only exception is a change of the stream's bracket length, which
//! rebuilds the pipeline: see [`Engine`]).

use std::io::IsTerminal;
use std::path::Path;
use std::time::Instant;

use mesopic_calibration::{
    Calibration, PupilModel as CalPupil, Response as CalResponse, TransferFunction,
};
use mesopic_pipeline::color::{ColorTransform, Mat4, PhotopicWeights};
use mesopic_pipeline::model::adaptation::Thresholds;
use mesopic_pipeline::model::PupilModel;
use mesopic_pipeline::pipeline::{
    FrameReport, Pipeline, PipelineSettings, SensorParams, StartState,
};
use mesopic_pipeline::radiance::{Response, MAX_EXPOSURES};
use mesopic_pipeline::render::{
    DisplayParams, MesopicCompression, Mode, Pupil, RenderSettings, Transfer,
};
use mesopic_pipeline::FrameMeta;
use mesopic_platform::recording::schema::MAX_STAGES;
use mesopic_platform::recording::Telemetry;
use mesopic_platform::{FrameFormat, FrameInfo, RawFrameBuf};

use crate::cmd::adaptation::parse_field;
use crate::error::CmdError;

/// Parses `--state CONES,RODS` (both finite and > 0).
pub fn parse_state(text: &str) -> Result<Thresholds, CmdError> {
    let bad = |d: &str| {
        CmdError::Usage(format!(
            "--state {text:?}: {d}; expected CONES,RODS thresholds in cd/m^2 and scotopic \
             cd/m^2, e.g. 0.01,0.002"
        ))
    };
    let (c, r) = text.split_once(',').ok_or_else(|| bad("no ','"))?;
    let num = |s: &str, name: &str| -> Result<f64, CmdError> {
        let v: f64 = s
            .trim()
            .parse()
            .map_err(|_| bad(&format!("{name} is not a number")))?;
        if !(v.is_finite() && v > 0.0) {
            return Err(bad(&format!("{name} must be a finite threshold > 0")));
        }
        Ok(v)
    };
    Ok(Thresholds {
        cones: num(c, "CONES")?,
        rods: num(r, "RODS")?,
    })
}

/// Parses `--start adapted-to:CD[:R]|state:CONES,RODS|goal` (cli.md's `process`/`run`).
pub fn parse_start(text: &str) -> Result<StartState, CmdError> {
    let t = text.trim();
    if t == "goal" {
        return Ok(StartState::AdaptedToGoal);
    }
    if let Some(rest) = t.strip_prefix("adapted-to:") {
        let f = parse_field("--start adapted-to", rest)?;
        return Ok(StartState::AdaptedTo { y: f.y, r: f.r });
    }
    if let Some(rest) = t.strip_prefix("state:") {
        return Ok(StartState::Explicit(parse_state(rest)?));
    }
    Err(CmdError::Usage(format!(
        "--start {text:?}: expected adapted-to:CD[:R], state:CONES,RODS or goal"
    )))
}

/// Parses `--mode full|photopic|scotopic`.
pub fn parse_mode(text: &str) -> Result<Mode, CmdError> {
    text.trim()
        .parse()
        .map_err(|e| CmdError::Usage(format!("--mode: {e}")))
}

/// Where frames come from, for the default calibration: the virtual camera's frames are the
/// simulated sensor's, and only its own calibration (`simulated-rgbp.toml`) turns them into
/// the right LMSR; the paper's Kodak matrix on them gives a strong colour cast.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameOrigin {
    /// A real camera or an unknown clip: the shipped default calibration.
    Camera,
    /// The virtual camera, live or recorded by `mesopic simulate`.
    SimulatedSensor,
}

impl FrameOrigin {
    /// The origin a clip's metadata states (`generator = mesopic simulate`, or `sensor =
    /// simulated` in clips of the virtual camera made by `mesopic record`, `run --record` and
    /// `process --out OUT.mcap`).
    pub fn of_clip(metadata: &std::collections::BTreeMap<String, String>) -> FrameOrigin {
        let simulated = metadata.get("generator").map(|g| g.trim()) == Some("mesopic simulate")
            || metadata.get("sensor").map(|g| g.trim()) == Some(SIMULATED_SENSOR);
        if simulated {
            FrameOrigin::SimulatedSensor
        } else {
            FrameOrigin::Camera
        }
    }

    /// The `sensor` metadata value of a clip of this origin (none for a camera).
    pub fn metadata_value(self) -> Option<&'static str> {
        match self {
            FrameOrigin::SimulatedSensor => Some(SIMULATED_SENSOR),
            FrameOrigin::Camera => None,
        }
    }
}

/// The `sensor` metadata value of clips whose frames come from the virtual camera.
pub const SIMULATED_SENSOR: &str = "simulated";

/// The calibration of `--calibration`, or the default for frames of `origin`.
pub fn load_calibration(path: Option<&Path>, origin: FrameOrigin) -> Result<Calibration, CmdError> {
    match (path, origin) {
        (Some(p), _) => Calibration::load(p).map_err(|e| CmdError::Usage(e.to_string())),
        (None, FrameOrigin::Camera) => Ok(Calibration::default()),
        (None, FrameOrigin::SimulatedSensor) => {
            let text = mesopic_calibration::format::SIMULATED_RGBP_TOML;
            Calibration::from_toml_str(text, "simulated-rgbp.toml (built in)")
                .map_err(|e| CmdError::Runtime(e.to_string()))
        }
    }
}

/// Worker threads: `requested`, or every core up to 8 (more bands than that stop paying off
/// at these frame sizes).
pub fn threads(requested: Option<usize>) -> Result<usize, CmdError> {
    match requested {
        Some(0) => Err(CmdError::Usage("--threads 0: expected at least 1".into())),
        Some(n) => Ok(n),
        None => Ok(std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
            .min(8)),
    }
}

/// The pipeline's sensor numbers from the calibration's `[sensor]`.
pub fn sensor_params(cal: &Calibration) -> Result<SensorParams, CmdError> {
    let s = &cal.sensor;
    let max_dn = s.white_level - s.black_level;
    let response = match &s.response {
        CalResponse::Linear => Response::linear(max_dn),
        CalResponse::Lut(lut) => Response::from_luts(
            max_dn,
            std::array::from_fn(|c| {
                (0..=max_dn)
                    .map(|z| lut.eval(c, f64::from(z) + f64::from(s.black_level)) as f32)
                    .collect()
            }),
        ),
    }
    .map_err(|e| CmdError::Usage(format!("calibration: sensor.response: {e}")))?;
    let color = ColorTransform {
        a: Mat4(s.a.map(|row| row.map(|v| v as f32))),
        scale: s.scale as f32,
        photopic: PhotopicWeights::default(),
        threads: 1,
    };
    color
        .validate()
        .map_err(|e| CmdError::Usage(format!("calibration: sensor: {e}")))?;
    Ok(SensorParams { response, color })
}

/// The pipeline's display model from the calibration's `[display]`.
pub fn display_params(cal: &Calibration) -> DisplayParams {
    let d = &cal.display;
    DisplayParams {
        m: d.m,
        transfer: match d.transfer {
            TransferFunction::Srgb => Transfer::Srgb,
            TransferFunction::Gamma(g) => Transfer::Gamma(g),
            TransferFunction::Linear => Transfer::Linear,
        },
        peak_luminance: d.peak_luminance,
    }
}

/// The viewer's pupil from the calibration's `[viewer]`.
pub fn pupil(cal: &Calibration) -> Pupil {
    match cal.viewer.pupil {
        CalPupil::PokornySmith => Pupil::Model(PupilModel::PokornySmith),
        CalPupil::MoonSpencer => Pupil::Model(PupilModel::MoonSpencer),
        CalPupil::DeGrootGebhard => Pupil::Model(PupilModel::DeGrootGebhard),
        CalPupil::Fixed(d) => Pupil::FixedDiameterMm(d),
    }
}

/// Everything an [`Engine`] needs besides the frames.
#[derive(Debug, Clone)]
pub struct EngineSpec {
    pub calibration: Calibration,
    pub mode: Mode,
    pub start: StartState,
    /// Model seconds per stream second (`--time-scale`).
    pub time_scale: f64,
    /// Put the photopic rendering on the left of the model's.
    pub side_by_side: bool,
    pub threads: usize,
    /// The paper's "compress mesopic and scotopic values as in Kirk et al." step
    /// (`--mesopic-compression`; off by default).
    pub mesopic_compression: MesopicCompression,
}

/// Streams raw frames through the pipeline into one RGB8 buffer ([`Engine::output`]), made
/// once: `3 * W * H` bytes, or `3 * 2W * H` side by side (photopic left, the model right).
///
/// Model time is the frames' own timestamps (times `time_scale` from the first frame on), so
/// a gap in a clip is one longer adaptation step. The exposure window is sized to the
/// stream's bracket length; when a source changes its bracket length (the virtual camera's
/// auto bracket), or a new exposure repeats one still in the window, the pipeline is rebuilt
/// with the viewer's current thresholds as its start state (the pipeline has no call that
/// empties only its window; the tone mapper's temporal state restarts). A stream whose
/// exposures repeat inside one bracket (two conflicts within one bracket length) falls back to
/// a window of one exposure, so the rebuilds stay rare.
pub struct Engine {
    spec: EngineSpec,
    format: FrameFormat,
    sensor: SensorParams,
    display: DisplayParams,
    model: Option<Pipeline>,
    photopic: Option<Pipeline>,
    exposures: usize,
    rgb: Vec<u8>,
    /// Side by side: the model's and the photopic frame before they are put together.
    side: [Vec<u8>; 2],
    first_ts: Option<u64>,
    last: Option<FrameReport>,
    rebuilds: u64,
    /// Frames processed; and the frame count at the last conflict rebuild.
    processed: u64,
    last_conflict: Option<u64>,
    /// Set when the stream's exposures keep repeating inside one bracket: from then on the
    /// window holds one exposure (no merge), instead of a rebuild every few frames.
    single: bool,
}

impl Engine {
    /// Checks the calibration against the stream's format; the pipeline itself is built on
    /// the first frame (its window length is that frame's bracket length).
    pub fn new(mut spec: EngineSpec, format: FrameFormat) -> Result<Engine, CmdError> {
        let s = &mut spec.calibration.sensor;
        if (s.black_level, s.white_level) != (format.black_level, format.white_level) {
            match s.response {
                // A linear response has no shape tied to the levels: the frames' own black
                // and white levels (recorded with every frame) define it.
                CalResponse::Linear => {
                    s.black_level = format.black_level;
                    s.white_level = format.white_level;
                }
                CalResponse::Lut(_) => {
                    return Err(CmdError::Usage(format!(
                        "the frames have black/white levels {}/{} DN, the calibration's \
                         measured response is for {}/{}; pass the --calibration of the camera \
                         that made them",
                        format.black_level, format.white_level, s.black_level, s.white_level
                    )))
                }
            }
        }
        if !(spec.time_scale.is_finite() && spec.time_scale > 0.0) {
            return Err(CmdError::Usage(format!(
                "--time-scale {}: expected a positive factor",
                spec.time_scale
            )));
        }
        let sensor = sensor_params(&spec.calibration)?;
        let display = display_params(&spec.calibration);
        let (w, h) = (format.width, format.height);
        let out_w = if spec.side_by_side { 2 * w } else { w };
        Ok(Engine {
            rgb: vec![0; 3 * out_w * h],
            side: if spec.side_by_side {
                [vec![0; 3 * w * h], vec![0; 3 * w * h]]
            } else {
                [Vec::new(), Vec::new()]
            },
            spec,
            format,
            sensor,
            display,
            model: None,
            photopic: None,
            exposures: 0,
            first_ts: None,
            last: None,
            rebuilds: 0,
            processed: 0,
            last_conflict: None,
            single: false,
        })
    }

    /// Width of [`Engine::output`], pixels.
    pub fn out_width(&self) -> usize {
        if self.spec.side_by_side {
            2 * self.format.width
        } else {
            self.format.width
        }
    }

    /// Height of [`Engine::output`].
    pub fn out_height(&self) -> usize {
        self.format.height
    }

    /// The last rendered frame, interleaved RGB8.
    pub fn output(&self) -> &[u8] {
        &self.rgb
    }

    /// The last frame's report (of the model's rendering).
    pub fn last(&self) -> Option<&FrameReport> {
        self.last.as_ref()
    }

    /// Times the pipeline was rebuilt for a new bracket (see [`Engine`]).
    pub fn rebuilds(&self) -> u64 {
        self.rebuilds
    }

    /// The model's rendering mode now.
    pub fn mode(&self) -> Mode {
        self.spec.mode
    }

    /// Renders the model in `mode` from the next frame on (the mode button of `mesopic run`).
    /// The pipeline has no runtime mode switch, so it is rebuilt with the viewer's current
    /// thresholds (this allocates: once per press, not per frame); the tone mapper's temporal
    /// state and the exposure window restart.
    pub fn set_mode(&mut self, mode: Mode) -> Result<(), CmdError> {
        if mode == self.spec.mode {
            return Ok(());
        }
        self.spec.mode = mode;
        if self.model.is_some() {
            self.model = None;
            self.model = Some(self.build(mode, self.exposures)?);
        }
        Ok(())
    }

    /// Puts the viewer back to the start state from the next frame on (the reset button of
    /// `mesopic run`): the adaptation state, the tone mapper's temporal state and the exposure
    /// window are forgotten. Allocation-free unless a pipeline was rebuilt mid-stream (its
    /// start is then the carried-over state, so it is built again with the run's start).
    pub fn reset_adaptation(&mut self) -> Result<(), CmdError> {
        // Without a last report, `build` (here and at a later bracket change) starts from
        // `spec.start`.
        self.last = None;
        let start = self.spec.start;
        if let Some(p) = self.model.as_mut() {
            if p.settings().start == start {
                p.reset();
            } else {
                self.model = None;
                self.model = Some(self.build(self.spec.mode, self.exposures)?);
            }
        }
        if let Some(p) = self.photopic.as_mut() {
            if p.settings().start == start {
                p.reset();
            } else {
                self.photopic = None;
                self.photopic = Some(self.build(Mode::Photopic, self.exposures)?);
            }
        }
        Ok(())
    }

    fn build(&self, mode: Mode, exposures: usize) -> Result<Pipeline, CmdError> {
        // A rebuild mid-stream carries the viewer's thresholds over.
        let start = match &self.last {
            Some(r) => StartState::Explicit(r.state),
            None => self.spec.start,
        };
        let settings = PipelineSettings {
            threads: self.spec.threads,
            exposures,
            start,
            render: RenderSettings {
                mode,
                pupil: pupil(&self.spec.calibration),
                mesopic_compression: self.spec.mesopic_compression,
                ..RenderSettings::default()
            },
            // The per-stage times of the telemetry (`run --record`, `process --out OUT.mcap`):
            // a few clock reads per frame, never feeding back into the output.
            measure_stages: true,
            ..PipelineSettings::default()
        };
        Pipeline::new(
            self.format.width,
            self.format.height,
            self.format.cfa,
            self.sensor.clone(),
            self.display,
            settings,
        )
        .map_err(|e| CmdError::Usage(format!("pipeline: {e}")))
    }

    fn rebuild(&mut self, exposures: usize) -> Result<(), CmdError> {
        let exposures = exposures.clamp(1, MAX_EXPOSURES);
        if self.model.is_some() {
            self.rebuilds += 1;
        }
        // The old pipelines go first: building the new ones beside them would hold two
        // frames' worth of buffers at once (the peak resident memory of `run`, docs/perf.md).
        self.model = None;
        self.photopic = None;
        self.model = Some(self.build(self.spec.mode, exposures)?);
        if self.spec.side_by_side {
            self.photopic = Some(self.build(Mode::Photopic, exposures)?);
        }
        self.exposures = exposures;
        Ok(())
    }

    /// Runs one raw frame through the pipeline(s) into [`Engine::output`].
    pub fn process(
        &mut self,
        buf: &RawFrameBuf,
        info: &FrameInfo,
    ) -> Result<FrameReport, CmdError> {
        let n = if self.single {
            1
        } else {
            usize::from(info.bracket_count.max(1))
        };
        if self.model.is_none() || n != self.exposures {
            self.rebuild(n)?;
        }
        let t0 = *self.first_ts.get_or_insert(info.meta.timestamp_ns);
        let ts = info.meta.timestamp_ns;
        let scaled = if ts >= t0 {
            t0 as f64 + (ts - t0) as f64 * self.spec.time_scale
        } else {
            ts as f64
        };
        let meta = FrameMeta {
            timestamp_ns: scaled as u64,
            ..info.meta
        };
        let view = buf
            .view()
            .map_err(|e| CmdError::Usage(format!("frame {}: {e}", meta.sequence)))?;
        let seq = meta.sequence;
        let push = |p: &mut Pipeline| {
            p.push_exposure(&view, &meta)
                .map_err(|e| CmdError::Usage(format!("frame {seq}: {e}")))
        };
        let pushed = push(self.model.as_mut().expect("built above"));
        if pushed.is_err() {
            // An exposure equal to one still in the window (the bracket changed): start a
            // fresh window at the current state and push again; a second failure is real.
            // Conflicts again within one bracket of the last: the stream repeats exposures
            // inside its bracket, so merge nothing from now on.
            let again = self
                .last_conflict
                .is_some_and(|at| self.processed - at <= self.exposures as u64);
            self.last_conflict = Some(self.processed);
            if again {
                self.single = true;
            }
            let n = if self.single { 1 } else { n };
            self.rebuild(n)?;
            push(self.model.as_mut().expect("built above"))?;
        }
        if let Some(p) = self.photopic.as_mut() {
            if push(p).is_err() {
                self.photopic = Some(self.build(Mode::Photopic, self.exposures)?);
                push(self.photopic.as_mut().expect("just built"))?;
            }
        }
        let render_err = |e: mesopic_pipeline::PipelineError| {
            CmdError::Runtime(format!("frame {seq}: render: {e}"))
        };
        let model = self.model.as_mut().expect("built above");
        let report = if let Some(photo) = self.photopic.as_mut() {
            let report = model.render(&mut self.side[0]).map_err(render_err)?;
            photo.render(&mut self.side[1]).map_err(render_err)?;
            // Row y of the wide frame: the photopic row, then the model's.
            let w3 = 3 * self.format.width;
            for (y, row) in self.rgb.chunks_exact_mut(2 * w3).enumerate() {
                row[..w3].copy_from_slice(&self.side[1][y * w3..(y + 1) * w3]);
                row[w3..].copy_from_slice(&self.side[0][y * w3..(y + 1) * w3]);
            }
            report
        } else {
            model.render(&mut self.rgb).map_err(render_err)?
        };
        self.last = Some(report);
        self.processed += 1;
        Ok(report)
    }
}

/// One frame's telemetry message: the viewer's state and goal, saturated pixels, the frames
/// dropped so far, the pipeline's stage times and `extra` stages (name, ms) of the caller's
/// own (e.g. the sink). Stages beyond the message's capacity are left out.
pub fn telemetry(
    info: &FrameInfo,
    report: &FrameReport,
    dropped: u64,
    extra: &[(&'static str, f64)],
) -> Telemetry {
    let t = &report.timings;
    let mut m = Telemetry {
        timestamp_ns: info.meta.timestamp_ns,
        sequence: info.meta.sequence,
        l_cones: report.state.cones,
        l_rods: report.state.rods,
        goal_cones: report.goal.cones,
        goal_rods: report.goal.rods,
        saturated_pixels: report.saturated_pixels,
        dropped,
        ..Telemetry::default()
    };
    let stages = [
        ("demosaic", t.demosaic_us * 1e-3),
        ("merge", t.merge_us * 1e-3),
        ("adapt", t.adapt_us * 1e-3),
        ("render", t.render_us * 1e-3),
    ];
    for (name, ms) in stages.iter().chain(extra).take(MAX_STAGES) {
        m.stages[m.n_stages] = (name, *ms);
        m.n_stages += 1;
    }
    m
}

/// A progress line on a terminal (frames, fps, time left), refreshed at most 5 times a
/// second; nothing when stderr is not a terminal (the caller prints one summary line).
pub struct Progress {
    tty: bool,
    start: Instant,
    last: Instant,
}

impl Default for Progress {
    fn default() -> Self {
        Self::new()
    }
}

impl Progress {
    /// Starts the clock.
    pub fn new() -> Progress {
        Progress {
            tty: std::io::stderr().is_terminal(),
            start: Instant::now(),
            last: Instant::now(),
        }
    }

    /// Frames per second since the start.
    pub fn fps(&self, done: u64) -> f64 {
        done as f64 / self.start.elapsed().as_secs_f64().max(1e-9)
    }

    /// Seconds since the start.
    pub fn elapsed_s(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }

    /// Redraws the bar for `done` of `total` frames.
    pub fn update(&mut self, done: u64, total: u64) {
        // 200 ms between redraws: smooth to the eye, negligible cost.
        if !self.tty || (self.last.elapsed().as_millis() < 200 && done < total) {
            return;
        }
        self.last = Instant::now();
        let fps = self.fps(done);
        let left = total.saturating_sub(done) as f64 / fps.max(1e-9);
        // Characters of the bar: fits an 80-column terminal with the numbers.
        const WIDTH: usize = 30;
        let filled = (done.min(total) as usize * WIDTH) / (total.max(1) as usize);
        eprint!(
            "\r[{}{}] {done}/{total} frames, {fps:.1} fps, {left:.0} s left ",
            "#".repeat(filled),
            ".".repeat(WIDTH - filled)
        );
        if done >= total {
            eprintln!();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn telemetry_carries_the_report_and_the_stage_times_in_ms() {
        use mesopic_pipeline::pipeline::StageTimings;
        let info = FrameInfo {
            meta: FrameMeta {
                sequence: 7,
                timestamp_ns: 1_500,
                exposure_s: 0.01,
                analogue_gain: 1.0,
            },
            bracket_index: 0,
            bracket_count: 1,
        };
        let report = FrameReport {
            sequence: 7,
            exposures: 1,
            state: Thresholds {
                cones: 2.0,
                rods: 3.0,
            },
            goal: Thresholds {
                cones: 4.0,
                rods: 5.0,
            },
            saturated_pixels: 11,
            visible_pixels: 0,
            kappa_mean: 0.0,
            adaptation: Default::default(),
            timings: StageTimings {
                demosaic_us: 1500.0,
                merge_us: 250.0,
                ..Default::default()
            },
        };
        let t = telemetry(&info, &report, 4, &[("sink", 0.5)]);
        assert_eq!((t.sequence, t.timestamp_ns, t.dropped), (7, 1_500, 4));
        assert_eq!(
            (t.l_cones, t.l_rods, t.goal_cones, t.goal_rods),
            (2.0, 3.0, 4.0, 5.0)
        );
        assert_eq!(t.saturated_pixels, 11);
        assert_eq!(t.n_stages, 5);
        assert_eq!(t.stages[0], ("demosaic", 1.5));
        assert_eq!(t.stages[1], ("merge", 0.25));
        assert_eq!(t.stages[4], ("sink", 0.5));
    }

    #[test]
    fn clips_of_the_virtual_camera_get_its_calibration() {
        let mut m = std::collections::BTreeMap::new();
        assert_eq!(FrameOrigin::of_clip(&m), FrameOrigin::Camera);
        m.insert("generator".to_string(), "mesopic record".to_string());
        assert_eq!(FrameOrigin::of_clip(&m), FrameOrigin::Camera);
        m.insert("sensor".to_string(), SIMULATED_SENSOR.to_string());
        assert_eq!(FrameOrigin::of_clip(&m), FrameOrigin::SimulatedSensor);
        assert_eq!(
            FrameOrigin::SimulatedSensor.metadata_value(),
            Some(SIMULATED_SENSOR)
        );
        let mut m = std::collections::BTreeMap::new();
        m.insert("generator".to_string(), "mesopic simulate".to_string());
        assert_eq!(FrameOrigin::of_clip(&m), FrameOrigin::SimulatedSensor);
    }

    #[test]
    fn state_needs_two_positive_finite_thresholds() {
        assert_eq!(
            parse_state("0.01, 0.002").unwrap(),
            Thresholds {
                cones: 0.01,
                rods: 0.002
            }
        );
        for bad in ["nan,1", "1,nan", "0,1", "1,-2", "1", "a,b", "inf,1"] {
            assert_eq!(parse_state(bad).unwrap_err().exit_code(), 2, "{bad}");
        }
    }

    #[test]
    fn start_states_parse_or_explain() {
        assert_eq!(
            parse_start("adapted-to:1e4").unwrap(),
            StartState::AdaptedTo { y: 1e4, r: None }
        );
        assert_eq!(
            parse_start("adapted-to:0.1:0.3").unwrap(),
            StartState::AdaptedTo {
                y: 0.1,
                r: Some(0.3)
            }
        );
        assert_eq!(
            parse_start("state:0.01,0.002").unwrap(),
            StartState::Explicit(Thresholds {
                cones: 0.01,
                rods: 0.002
            })
        );
        assert_eq!(parse_start("goal").unwrap(), StartState::AdaptedToGoal);
        for bad in ["adapted:1", "state:1", "adapted-to:-1", "1e4"] {
            let e = parse_start(bad).unwrap_err();
            assert_eq!(e.exit_code(), 2, "{bad}");
        }
    }
}
