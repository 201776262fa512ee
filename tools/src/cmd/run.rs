//! `mesopic run`: the live loop, source -> pipeline -> display sink (and optionally an MCAP
//! recording), with a capture thread and a bounded queue in between ([`crate::live`]): when
//! the pipeline falls behind a live source, frames are dropped and counted rather than the
//! latency growing. A status line once per second on stderr (fps, latency from capture to
//! display, drops, the viewer's adaptation state); SIGINT / SIGTERM stop the run cleanly (the
//! queue drained, the sinks and the recording finished). Every option can also come from a
//! TOML file (`--config RUN.toml`, see [`crate::live::config`]); flags override it.
//!
//! With no options it films the virtual camera's `dark-room` scenario (the paper's Figure 8:
//! sunlight, then a candle-lit room) at 660x368, 10 fps and the scenario's 60x timelapse, for
//! [`DEFAULT_FRAMES`] frames (9 s): 1 minute of sun and 8 minutes in the room, and writes PNG
//! frames to `./mesopic-out/`.
//!
//! Sources are opened in one place, [`open_source`]: `sim:SCENARIO` (the virtual camera, paced
//! to its frame rate) and `clip:PATH` (read as fast as the pipeline goes, nothing dropped,
//! unless `--pace realtime`). The camera schemes `aravis:`, `v4l2:` and `libcamera:` belong to
//! backends behind cargo features.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use clap::Args;
use mesopic_platform::exposure_control::{AutoBracket, AutoBracketConfig};
use mesopic_platform::recording::{self, ClipReader};
use mesopic_platform::virtual_camera::scenario::{Illuminant, Scenario};
use mesopic_platform::virtual_camera::{
    ExposureMode, VirtualCamera, VirtualCameraConfig, MIN_EXPOSURE_S,
};
use mesopic_platform::{BracketEntry, BracketSchedule, FrameFormat};

use super::process::{clip_error, nominal_fps, positive};
use super::simulate::parse_size;
use crate::error::CmdError;
use crate::live::buttons::{self, ButtonArgs, ButtonConfig, ChipArgs};
use crate::live::clips::{ClipSpec, ClipSwitch};
use crate::live::config::{ConfigFile, Kind, Resolver};
use crate::live::ring::FrameRing;
use crate::live::strobe::{self, StrobeArgs, StrobeConfig};
use crate::live::{self, AutoExposure, CaptureSettings, Latency, LiveSource, Pacing, StatusClock};
use crate::setup::{self, Engine, EngineSpec, FrameOrigin};
use crate::sinks::{self, Chroma, SinkSpec};

/// Frames of the default run: 9 s of video, 9 minutes of the dark room at its 60x timelapse.
pub const DEFAULT_FRAMES: &str = "90";

/// Most frames one run may be asked for: 10 million frames is days of video, more is a typo.
pub const MAX_FRAMES: u64 = 10_000_000;

/// White luminance of the `chart` scenario when run live: an office-lit chart.
const CHART_CD_M2: f64 = 100.0;

/// Default frames of queue between capture and processing: one frame waiting while one is
/// processed keeps the pipeline busy and the latency at about two frame times.
const DEFAULT_QUEUE: &str = "1";

/// Most frames of queue: each is a raw frame of memory, and a long queue is latency.
const MAX_QUEUE: usize = 64;

/// Longest `sink_delay_ms` (a test aid): 10 s per frame is already a stopped display.
const MAX_SINK_DELAY_MS: f64 = 10_000.0;

/// First exposure of the auto-bracket controller before it has seen a frame: 1 ms, the
/// middle of the virtual camera's range in stops; the controller moves 2 stops per frame.
const AUTO_START_S: f64 = 1e-3;

/// Options shared by `mesopic run` and `mesopic record`: where frames come from.
#[derive(Debug, Clone, Default, Args)]
pub struct SourceArgs {
    /// sim:SCENARIO (dark-room, balcony, sunset, moonlight, chart) or clip:PATH.mcap; aravis:,
    /// v4l2: and libcamera: need a binary built with their cargo feature. [default:
    /// sim:dark-room]
    #[arg(long, value_name = "SOURCE")]
    pub source: Option<String>,
    /// sim: sensor size, multiples of 4. [default: 660x368]
    #[arg(long, value_name = "WxH")]
    pub size: Option<String>,
    /// sim: frames per second. [default: 10]
    #[arg(long, value_name = "F", allow_hyphen_values = true)]
    pub fps: Option<String>,
    /// sim: scene seconds per video second (default: the scenario's, 60 for dark-room).
    #[arg(long, value_name = "K", allow_hyphen_values = true)]
    pub time_scale: Option<String>,
    /// sim: exposure times in seconds cycled one per frame (e.g. 0.05,0.4,3); auto (the
    /// auto-bracket controller, from the frames' statistics); or oracle (the virtual camera's
    /// bracket from the scene's known luminance). [default: auto]
    #[arg(long, value_name = "E1,E2,..|auto|oracle", allow_hyphen_values = true)]
    pub bracket: Option<String>,
    /// sim: noise seed. [default: 1]
    #[arg(long, value_name = "N", allow_hyphen_values = true)]
    pub seed: Option<String>,
    /// realtime: take frames at the source's rate, dropping frames when the consumer falls
    /// behind; fast: as fast as the consumer goes, nothing dropped. [default: realtime for
    /// sim:, fast for clip:; cameras pace themselves]
    #[arg(long, value_name = "realtime|fast")]
    pub pace: Option<String>,
    /// Frames of queue between capture and the consumer. [default: 1]
    #[arg(long, value_name = "N", allow_hyphen_values = true)]
    pub queue: Option<String>,
    /// Test aid: sleep this long after each frame's sink write, to make a slow display.
    #[arg(long, value_name = "MS", hide = true, allow_hyphen_values = true)]
    pub sink_delay_ms: Option<String>,
    /// A TOML file with any of these options (keys as the flags, `_` for `-`); flags win.
    #[arg(long, value_name = "RUN.toml")]
    pub config: Option<PathBuf>,
}

/// Arguments of `mesopic run`.
#[derive(Debug, Clone, Args)]
#[command(after_help = "Examples:\n  mesopic run\n  \
    mesopic run --source sim:moonlight --display y4m:- | mpv -\n  \
    mesopic run --source clip:dark.mcap --display png:frames/ --frames 30\n  \
    mesopic run --source sim:balcony --display fb:/dev/fb0 --record balcony.mcap\n  \
    mesopic run --config run.toml --frames 100\n\n\
    --display fb:FILE?format=rgb565&size=800x480 writes into a file standing in for a \
    framebuffer (formats rgb565, xrgb8888, xbgr8888, rgb888, bgr888).")]
pub struct RunArgs {
    #[command(flatten)]
    pub src: SourceArgs,
    /// y4m:- (stdout), y4m:FILE, png:DIR, fb:/dev/fbN, fb:FILE?format=FMT&size=WxH or none.
    /// [default: png:./mesopic-out/]
    #[arg(long, value_name = "SINK")]
    pub display: Option<String>,
    /// Record the raw frames the pipeline takes into this MCAP clip (frames dropped behind the
    /// pipeline are not recorded: they show as sequence gaps); see --record-processed and
    /// --record-telemetry.
    #[arg(long, value_name = "PATH.mcap")]
    pub record: Option<String>,
    /// With --record: also the rendered frames (foxglove.RawImage).
    #[arg(long)]
    pub record_processed: bool,
    /// With --record: also the per-frame telemetry.
    #[arg(long)]
    pub record_telemetry: bool,
    /// Frames to take from the source (a clip stops at its end). [default: 90]
    #[arg(long, value_name = "N", allow_hyphen_values = true)]
    pub frames: Option<String>,
    /// Calibration TOML (default: the simulated sensor's for the virtual camera and its clips,
    /// else the shipped Kodak TRUESENSE + Apple display pair).
    #[arg(long, value_name = "C.toml")]
    pub calibration: Option<String>,
    /// full, photopic or scotopic. [default: full]
    #[arg(long, value_name = "MODE")]
    pub mode: Option<String>,
    /// The viewer at the first frame: adapted-to:CD[:R], state:CONES,RODS or goal. [default:
    /// goal]
    #[arg(long, value_name = "START", allow_hyphen_values = true)]
    pub start: Option<String>,
    /// Photopic rendering on the left of the model's.
    #[arg(long)]
    pub side_by_side: bool,
    /// Y4M chroma: 444 or 420jpeg. [default: 444]
    #[arg(long, value_name = "444|420jpeg")]
    pub chroma: Option<String>,
    /// Worker threads (default: all cores, up to 8).
    #[arg(long, value_name = "N", allow_hyphen_values = true)]
    pub threads: Option<String>,
    /// Print a summary (frames, drops, latency, the viewer's state) as JSON on stdout (not
    /// with --display y4m:-).
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub chip: ChipArgs,
    #[command(flatten)]
    pub buttons: Box<ButtonArgs>,
    #[command(flatten)]
    pub strobe: Box<StrobeArgs>,
}

/// Keys of `run --config` and their types (the source keys, then run's own).
pub const SOURCE_KEYS: &[(&str, Kind)] = &[
    ("source", Kind::Str),
    ("size", Kind::Str),
    ("fps", Kind::Num),
    ("time_scale", Kind::Num),
    ("bracket", Kind::StrOrNums),
    ("seed", Kind::Int),
    ("pace", Kind::Str),
    ("queue", Kind::Int),
    ("sink_delay_ms", Kind::Num),
];

const RUN_KEYS: &[(&str, Kind)] = &[
    ("display", Kind::Str),
    ("record", Kind::Str),
    ("record_processed", Kind::Bool),
    ("record_telemetry", Kind::Bool),
    ("frames", Kind::Int),
    ("calibration", Kind::Str),
    ("mode", Kind::Str),
    ("start", Kind::Str),
    ("side_by_side", Kind::Bool),
    ("chroma", Kind::Str),
    ("threads", Kind::Int),
];

/// Loads `--config` with the source keys and `own` keys.
pub fn load_config(path: Option<&Path>, own: &[(&str, Kind)]) -> Result<Resolver, CmdError> {
    let config = match path {
        Some(p) => {
            let keys: Vec<(&str, Kind)> = SOURCE_KEYS.iter().chain(own).copied().collect();
            Some(ConfigFile::load(p, &keys)?)
        }
        None => None,
    };
    Ok(Resolver::new(config))
}

/// A parsed `--source`.
#[derive(Debug, Clone, PartialEq)]
pub enum SourceSpec {
    Sim(Scenario),
    Clip(PathBuf),
    /// `v4l2:/dev/videoN[?options]`: the text after the scheme.
    #[cfg(feature = "v4l2")]
    V4l2(String),
    /// `libcamera:ID[?options]`: the text after the scheme.
    #[cfg(feature = "libcamera")]
    Libcamera(String),
    /// `aravis:ADDRESS[?options]`: the text after the scheme.
    #[cfg(feature = "aravis")]
    Aravis(String),
}

/// Parses `--source`; camera schemes of other builds and unknown schemes are usage errors.
pub fn parse_source(text: &str) -> Result<SourceSpec, CmdError> {
    let t = text.trim();
    let (scheme, rest) = t.split_once(':').ok_or_else(|| {
        CmdError::Usage(format!(
            "--source {text:?}: expected sim:SCENARIO or clip:PATH"
        ))
    })?;
    match scheme {
        "sim" => Scenario::parse(rest.trim(), CHART_CD_M2, Illuminant::D65)
            .map(SourceSpec::Sim)
            .map_err(|e| CmdError::Usage(format!("--source {text:?}: {e}"))),
        "clip" if rest.trim().is_empty() => Err(CmdError::Usage(format!(
            "--source {text:?}: clip: needs a path to an .mcap clip"
        ))),
        "clip" => Ok(SourceSpec::Clip(PathBuf::from(rest.trim()))),
        #[cfg(feature = "v4l2")]
        "v4l2" => Ok(SourceSpec::V4l2(rest.to_string())),
        #[cfg(feature = "libcamera")]
        "libcamera" => Ok(SourceSpec::Libcamera(rest.to_string())),
        #[cfg(feature = "aravis")]
        "aravis" => Ok(SourceSpec::Aravis(rest.to_string())),
        #[allow(unreachable_patterns)] // the schemes of the backends built in match above
        "aravis" | "v4l2" | "libcamera" => Err(CmdError::Usage(format!(
            "--source {text:?}: the {scheme} backend is not built in this binary (cargo \
             feature `{scheme}` of mesopic-platform)"
        ))),
        _ => Err(CmdError::Usage(format!(
            "--source {text:?}: unknown source scheme {scheme:?}; expected sim:SCENARIO or \
             clip:PATH (aravis:, v4l2:, libcamera: with their cargo features)"
        ))),
    }
}

/// The exposure control asked for by `--bracket`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum BracketChoice {
    /// The auto-bracket controller (platform's `exposure_control`).
    Auto,
    /// The virtual camera's oracle bracket (it knows the scene's luminance).
    Oracle,
    Fixed(BracketSchedule),
}

/// Parses `--bracket E1,E2,..|auto|oracle` (seconds, unity gain).
pub fn parse_bracket(text: &str) -> Result<BracketChoice, CmdError> {
    match text.trim() {
        "auto" => return Ok(BracketChoice::Auto),
        "oracle" => return Ok(BracketChoice::Oracle),
        _ => {}
    }
    let mut entries = [BracketEntry {
        exposure_s: 0.0,
        gain: 1.0,
    }; mesopic_platform::MAX_BRACKET + 1];
    let mut n = 0;
    for part in text.split(',') {
        if n == entries.len() {
            n += 1;
            break;
        }
        let e = positive("--bracket exposure", part)?;
        if entries[..n].iter().any(|x| x.exposure_s == e) {
            return Err(CmdError::Usage(format!(
                "--bracket {text:?}: exposure {e} s twice; a bracket needs distinct exposures"
            )));
        }
        entries[n].exposure_s = e;
        n += 1;
    }
    let b = BracketSchedule::new(&entries[..n.min(entries.len())])
        .map_err(|e| CmdError::Usage(format!("--bracket {text:?}: {e}")))?;
    Ok(BracketChoice::Fixed(b))
}

/// Parses `--pace realtime|fast`.
fn parse_pace(text: &str) -> Result<bool, CmdError> {
    match text.trim() {
        "realtime" => Ok(true),
        "fast" => Ok(false),
        _ => Err(CmdError::Usage(format!(
            "--pace {text:?}: expected realtime or fast"
        ))),
    }
}

/// Parses a whole number of frames from 1 to `max`.
pub fn parse_count(what: &str, text: &str, max: u64) -> Result<u64, CmdError> {
    text.trim()
        .parse::<u64>()
        .ok()
        .filter(|n| (1..=max).contains(n))
        .ok_or_else(|| {
            CmdError::Usage(format!(
                "{what} {text:?}: expected a whole number from 1 to {max}"
            ))
        })
}

/// Everything [`open_source`] needs: the parsed `--source` and the virtual camera's options.
#[derive(Debug, Clone)]
pub struct SourceRequest {
    /// The `--source` text, for messages.
    pub text: String,
    pub spec: SourceSpec,
    pub size: (usize, usize),
    pub fps: f64,
    pub time_scale: Option<f64>,
    pub bracket: BracketChoice,
    /// True if `--bracket` was given (a clip cannot follow a fixed bracket).
    pub bracket_given: bool,
    pub seed: u64,
}

/// An open source and what the loop needs to know about it.
pub struct OpenedSource {
    pub source: LiveSource,
    /// Nominal frames per second (the Y4M rate, the pacing).
    pub fps: f64,
    /// `sim:dark-room`, `clip:PATH`: for messages.
    pub label: String,
    /// For the default calibration.
    pub origin: FrameOrigin,
    /// How the source is read unless `--pace` says otherwise.
    pub pacing: Pacing,
    /// Whether `--pace` may change the pacing (not for cameras, which pace themselves).
    pub pace_settable: bool,
    /// The auto-bracket controller's exposure limits (min, max), when `--bracket auto` applies.
    pub auto_limits: Option<(f64, f64)>,
    /// Metadata for a recording of this source.
    pub metadata: BTreeMap<String, String>,
    /// The file the frames are read from, if any (a recording must not overwrite it).
    pub file: Option<PathBuf>,
}

/// Refuses to write a clip over the file the source reads.
pub fn refuse_overwrite(source_file: Option<&Path>, out: &Path) -> Result<(), CmdError> {
    let Some(src) = source_file else {
        return Ok(());
    };
    let same = match (src.canonicalize(), out.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => src == out,
    };
    if same {
        return Err(CmdError::Usage(format!(
            "{}: the output is the clip being read; write to another file",
            out.display()
        )));
    }
    Ok(())
}

// ============================== Source opening ==============================
// Every `--source` scheme is opened here; camera backends add their match arms below.

/// Opens the source of `req`.
pub fn open_source(req: &SourceRequest) -> Result<OpenedSource, CmdError> {
    let usage = CmdError::Usage;
    let mut metadata = BTreeMap::new();
    metadata.insert("source".to_string(), req.text.trim().to_string());
    match &req.spec {
        SourceSpec::Sim(scenario) => {
            let (width, height) = req.size;
            let time_scale = req
                .time_scale
                .unwrap_or_else(|| scenario.default_time_scale());
            let exposure = match req.bracket {
                BracketChoice::Oracle => ExposureMode::Auto,
                BracketChoice::Fixed(b) => ExposureMode::Fixed(b),
                // A placeholder until the capture loop programs the controller's first
                // bracket (before the first frame).
                BracketChoice::Auto => ExposureMode::Fixed(
                    BracketSchedule::single(MIN_EXPOSURE_S, 1.0).expect("a valid exposure"),
                ),
            };
            let config = VirtualCameraConfig {
                exposure,
                width,
                height,
                fps: req.fps,
                time_scale,
                seed: req.seed,
                ..VirtualCameraConfig::new(*scenario)
            };
            config
                .validate()
                .map_err(|e| usage(format!("--source {}: {e}", req.text)))?;
            let max_exposure = config.max_exposure_s().max(MIN_EXPOSURE_S);
            let cam = VirtualCamera::new(config).map_err(|e| usage(e.to_string()))?;
            for (k, v) in [
                ("scenario", scenario.name().to_string()),
                ("seed", req.seed.to_string()),
                ("fps", req.fps.to_string()),
                ("time_scale", time_scale.to_string()),
                ("sensor", setup::SIMULATED_SENSOR.to_string()),
            ] {
                metadata.insert(k.to_string(), v);
            }
            Ok(OpenedSource {
                source: Box::new(cam),
                fps: req.fps,
                label: format!("sim:{}", scenario.name()),
                origin: FrameOrigin::SimulatedSensor,
                pacing: Pacing::Realtime(req.fps),
                pace_settable: true,
                auto_limits: (req.bracket == BracketChoice::Auto)
                    .then_some((MIN_EXPOSURE_S, max_exposure)),
                metadata,
                file: None,
            })
        }
        SourceSpec::Clip(path) => {
            if req.bracket_given && req.bracket != BracketChoice::Auto {
                return Err(usage(format!(
                    "--bracket with --source {}: a clip's exposures are the recorded ones",
                    req.text
                )));
            }
            let pre = recording::inspect(path).map_err(clip_error)?;
            let origin = FrameOrigin::of_clip(&pre.metadata);
            let reader = ClipReader::open(path).map_err(clip_error)?;
            let fps = nominal_fps(&pre);
            for (k, v) in &pre.metadata {
                metadata.entry(k.clone()).or_insert_with(|| v.clone());
            }
            if let Some(v) = origin.metadata_value() {
                metadata.insert("sensor".to_string(), v.to_string());
            }
            Ok(OpenedSource {
                source: Box::new(reader),
                fps,
                label: format!("clip:{}", path.display()),
                origin,
                pacing: Pacing::Fast,
                pace_settable: true,
                auto_limits: None,
                metadata,
                file: Some(path.clone()),
            })
        }
        #[cfg(feature = "v4l2")]
        SourceSpec::V4l2(text) => {
            use mesopic_platform::backends::v4l2::{V4l2Camera, V4l2Config};
            use mesopic_platform::{FrameSource as _, SourceError};
            let fail = |e: SourceError| camera_error(&req.text, e);
            // The options' errors name the source themselves.
            let cfg = V4l2Config::parse(text).map_err(|e| usage(format!("--source {e}")))?;
            let mut cam = V4l2Camera::open(&cfg).map_err(fail)?;
            if let BracketChoice::Fixed(b) = req.bracket {
                cam.set_bracket(&b).map_err(fail)?;
            }
            refuse_oracle(&req.bracket)?;
            let fps = cam.nominal_fps().unwrap_or(req.fps);
            let auto_limits = (req.bracket == BracketChoice::Auto)
                .then(|| cam.exposure_range())
                .flatten();
            metadata.insert(
                "fourcc".to_string(),
                cam.geometry().layout.fourcc.to_string(),
            );
            Ok(OpenedSource {
                source: Box::new(cam),
                fps,
                label: format!("v4l2:{}", text.split('?').next().unwrap_or(text)),
                origin: FrameOrigin::Camera,
                pacing: Pacing::SelfPaced,
                pace_settable: false,
                auto_limits,
                metadata,
                file: None,
            })
        }
        #[cfg(feature = "libcamera")]
        SourceSpec::Libcamera(text) => {
            use mesopic_platform::backends::libcamera::{LibcameraCamera, LibcameraConfig};
            use mesopic_platform::{FrameSource as _, SourceError};
            let fail = |e: SourceError| camera_error(&req.text, e);
            let cfg = LibcameraConfig::parse(text).map_err(|e| usage(format!("--source {e}")))?;
            let mut cam = LibcameraCamera::open(&cfg).map_err(fail)?;
            if let BracketChoice::Fixed(b) = req.bracket {
                cam.set_bracket(&b).map_err(fail)?;
            }
            refuse_oracle(&req.bracket)?;
            let auto_limits = (req.bracket == BracketChoice::Auto).then(|| cam.exposure_range());
            metadata.insert(
                "fourcc".to_string(),
                cam.geometry().layout.fourcc.to_string(),
            );
            Ok(OpenedSource {
                source: Box::new(cam),
                fps: req.fps,
                label: format!("libcamera:{}", cfg.id),
                origin: FrameOrigin::Camera,
                pacing: Pacing::SelfPaced,
                pace_settable: false,
                auto_limits,
                metadata,
                file: None,
            })
        }
        #[cfg(feature = "aravis")]
        SourceSpec::Aravis(text) => {
            use mesopic_platform::backends::aravis::{AravisCamera, AravisConfig};
            use mesopic_platform::SourceError;
            let fail = |e: SourceError| camera_error(&req.text, e);
            let mut config = AravisConfig::parse(text).map_err(fail)?;
            if let BracketChoice::Fixed(b) = req.bracket {
                config.bracket = b;
            }
            refuse_oracle(&req.bracket)?;
            let cam = AravisCamera::open(config).map_err(fail)?;
            let auto_limits = (req.bracket == BracketChoice::Auto).then(|| cam.exposure_range());
            metadata.insert(
                "pixel_format".to_string(),
                cam.pixel_layout().name.to_string(),
            );
            Ok(OpenedSource {
                source: Box::new(cam),
                fps: req.fps,
                label: format!("aravis:{}", text.split('?').next().unwrap_or(text)),
                origin: FrameOrigin::Camera,
                pacing: Pacing::SelfPaced,
                pace_settable: false,
                auto_limits,
                metadata,
                file: None,
            })
        }
    }
}

/// A camera backend's error with the exit code cli.md gives it: a bad source (no such device,
/// bad options, a format the CFA cannot use) is exit 2; a camera that fails, does not answer
/// or is lost, exit 1.
#[cfg(any(feature = "v4l2", feature = "libcamera", feature = "aravis"))]
fn camera_error(source: &str, e: mesopic_platform::SourceError) -> CmdError {
    use mesopic_platform::ErrorKind;
    match mesopic_platform::Error::kind(&e) {
        ErrorKind::Other | ErrorKind::Unsupported => {
            CmdError::Usage(format!("--source {source}: {e}"))
        }
        _ => CmdError::Runtime(format!("--source {source}: {e}")),
    }
}

/// `--bracket oracle` follows the virtual camera's known scene: no real camera has one.
#[cfg(any(feature = "v4l2", feature = "libcamera", feature = "aravis"))]
fn refuse_oracle(bracket: &BracketChoice) -> Result<(), CmdError> {
    if *bracket == BracketChoice::Oracle {
        return Err(CmdError::Usage(
            "--bracket oracle is the virtual camera's; use auto".into(),
        ));
    }
    Ok(())
}

// ============================ End of source opening ============================

/// The resolved source options of `run` / `record`: the request and the loop's settings.
pub struct SourceSetup {
    pub opened: OpenedSource,
    pub pacing: Pacing,
    pub queue: usize,
    pub sink_delay: Option<Duration>,
}

/// Resolves the source options (flags over `--config` over defaults) and opens the source.
pub fn setup_source(a: &SourceArgs, r: &Resolver) -> Result<SourceSetup, CmdError> {
    let text = r.value(a.source.as_deref(), "source", "sim:dark-room");
    let spec = text.parse(parse_source)?;
    let size = r
        .value(a.size.as_deref(), "size", "660x368")
        .parse(parse_size)?;
    let fps = r
        .value(a.fps.as_deref(), "fps", "10")
        .parse(|t| positive("--fps", t))?;
    let time_scale = match r.get(a.time_scale.as_deref(), "time_scale", None) {
        Some(s) => Some(s.parse(|t| positive("--time-scale", t))?),
        None => None,
    };
    let bracket_setting = r.get(a.bracket.as_deref(), "bracket", None);
    let bracket = match &bracket_setting {
        Some(s) => s.parse(parse_bracket)?,
        None => BracketChoice::Auto,
    };
    let seed = r.value(a.seed.as_deref(), "seed", "1").parse(|t| {
        t.trim()
            .parse::<u64>()
            .map_err(|_| CmdError::Usage(format!("--seed {t:?}: expected a whole number")))
    })?;
    let pace = match r.get(a.pace.as_deref(), "pace", None) {
        Some(s) => Some(s.parse(parse_pace)?),
        None => None,
    };
    let queue = r
        .value(a.queue.as_deref(), "queue", DEFAULT_QUEUE)
        .parse(|t| parse_count("--queue", t, MAX_QUEUE as u64))? as usize;
    let sink_delay = match r.get(a.sink_delay_ms.as_deref(), "sink_delay_ms", None) {
        Some(s) => {
            let ms = s.parse(|t| {
                t.trim()
                    .parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite() && (0.0..=MAX_SINK_DELAY_MS).contains(v))
                    .ok_or_else(|| {
                        CmdError::Usage(format!(
                            "--sink-delay-ms {t:?}: expected 0 to {MAX_SINK_DELAY_MS} ms"
                        ))
                    })
            })?;
            Some(Duration::from_secs_f64(ms * 1e-3))
        }
        None => None,
    };
    let req = SourceRequest {
        text: text.value.clone(),
        spec,
        size,
        fps,
        time_scale,
        bracket,
        bracket_given: bracket_setting.is_some(),
        seed,
    };
    let opened = text.parse(|_| open_source(&req))?;
    let pacing = match (pace, opened.pace_settable) {
        (Some(true), true) => Pacing::Realtime(opened.fps),
        (Some(false), true) => Pacing::Fast,
        _ => opened.pacing,
    };
    Ok(SourceSetup {
        opened,
        pacing,
        queue,
        sink_delay,
    })
}

/// The auto-bracket controller for a source with these exposure limits.
pub fn auto_exposure(limits: Option<(f64, f64)>, format: &FrameFormat) -> Option<AutoExposure> {
    let (min, max) = limits?;
    let controller = AutoBracket::new(AutoBracketConfig::new(min, max), AUTO_START_S).ok()?;
    Some(AutoExposure::new(controller, format.white_level))
}

/// Mean, p50, p99 and max of a latency histogram as JSON.
pub fn latency_json(l: &Latency) -> serde_json::Value {
    let (mean, max) = l.mean_max_ms();
    serde_json::json!({
        "mean_ms": mean,
        "median_ms": l.quantile_ms(0.5),
        "p99_ms": l.quantile_ms(0.99),
        "max_ms": max,
    })
}

pub fn run(args: &RunArgs) -> Result<(), CmdError> {
    let keys: Vec<(&str, Kind)> = RUN_KEYS
        .iter()
        .chain(buttons::CHIP_KEYS)
        .chain(buttons::BUTTON_KEYS)
        .chain(strobe::STROBE_KEYS)
        .copied()
        .collect();
    let r = load_config(args.src.config.as_deref(), &keys)?;
    let display_text = r.value(args.display.as_deref(), "display", "png:./mesopic-out/");
    let display = display_text.parse(SinkSpec::parse_display)?;
    let frames = r
        .value(args.frames.as_deref(), "frames", DEFAULT_FRAMES)
        .parse(|t| parse_count("--frames", t, MAX_FRAMES))?;
    let mode = r
        .value(args.mode.as_deref(), "mode", "full")
        .parse(setup::parse_mode)?;
    let start = r
        .value(args.start.as_deref(), "start", "goal")
        .parse(setup::parse_start)?;
    let chroma = r
        .value(args.chroma.as_deref(), "chroma", "444")
        .parse(Chroma::parse)?;
    let threads = match r.get(args.threads.as_deref(), "threads", None) {
        Some(s) => s.parse(|t| {
            let n = t.trim().parse::<usize>().map_err(|_| {
                CmdError::Usage(format!("--threads {t:?}: expected a whole number"))
            })?;
            setup::threads(Some(n))
        })?,
        None => setup::threads(None)?,
    };
    let side_by_side = r.switch(args.side_by_side, "side_by_side");
    let record = r.get(args.record.as_deref(), "record", None);
    let record_processed = r.switch(args.record_processed, "record_processed");
    let record_telemetry = r.switch(args.record_telemetry, "record_telemetry");
    let button_cfg = ButtonConfig::resolve(&args.chip, &args.buttons, &r)?;
    let record_button = button_cfg.as_ref().is_some_and(ButtonConfig::has_record);
    let strobe_cfg = StrobeConfig::resolve(&args.chip, &args.strobe, &r)?;
    if let (Some(b), Some(s)) = (&button_cfg, &strobe_cfg) {
        if let Some((role, _)) = b.lines.iter().find(|(_, l)| *l == s.line) {
            return Err(CmdError::Usage(format!(
                "--strobe {}: line {} is already the {} button's",
                s.line,
                s.line,
                buttons::role_name(*role)
            )));
        }
    }
    if (record_processed || record_telemetry) && record.is_none() && !record_button {
        return Err(CmdError::Usage(
            "--record-processed / --record-telemetry need --record PATH.mcap or \
             --button-record LINE"
                .into(),
        ));
    }
    if args.json && display == SinkSpec::Y4mStdout {
        return Err(CmdError::Usage(
            "--json with --display y4m:-: stdout carries the Y4M stream".into(),
        ));
    }
    let calibration_path = r.get(args.calibration.as_deref(), "calibration", None);
    let SourceSetup {
        opened,
        pacing,
        queue,
        sink_delay,
    } = setup_source(&args.src, &r)?;
    let OpenedSource {
        mut source,
        fps,
        label,
        origin,
        auto_limits,
        mut metadata,
        file,
        ..
    } = opened;
    let calibration = match &calibration_path {
        Some(s) => s.parse(|t| setup::load_calibration(Some(Path::new(t)), origin))?,
        None => setup::load_calibration(None, origin)?,
    };
    let format = source.format();
    let spec = EngineSpec {
        calibration,
        mode,
        start,
        // Sources deliver their own clock (the virtual camera's is scene time already).
        time_scale: 1.0,
        side_by_side,
        threads,
        mesopic_compression: mesopic_pipeline::render::MesopicCompression::Off,
    };
    let mut engine =
        Engine::new(spec, format).map_err(|e| CmdError::Usage(format!("{label}: {e}")))?;
    let (ow, oh) = (engine.out_width(), engine.out_height());
    let mut sink = sinks::open(&display, ow, oh, fps, chroma)?;
    metadata.insert("generator".to_string(), "mesopic run".to_string());
    let clip_spec = ClipSpec {
        format,
        processed: record_processed.then_some((ow, oh)),
        telemetry: record_telemetry,
        metadata,
    };
    let record_dir = button_cfg.as_ref().and_then(|b| b.record_dir.clone());
    let mut clips = match (&record, record_dir) {
        (_, Some(dir)) => ClipSwitch::new(clip_spec, &dir, "clip", file.as_deref()),
        (Some(s), None) => ClipSwitch::beside(clip_spec, Path::new(&s.value), file.as_deref()),
        (None, None) => ClipSwitch::new(
            clip_spec,
            Path::new(buttons::DEFAULT_RECORD_DIR),
            "clip",
            file.as_deref(),
        ),
    };
    if record_button {
        clips.create_dir()?;
    }
    // The GPIO lines before the first clip: a line that cannot be opened leaves no file.
    let mut controls = match &button_cfg {
        Some(b) => Some(buttons::open(b, mode, record.is_some())?),
        None => None,
    };
    let strobe_line = match &strobe_cfg {
        Some(c) => Some(strobe::open(c, 1.0 / fps)?),
        None => None,
    };
    if let Some(s) = &record {
        s.parse(|p| clips.start_at(Path::new(p)))?;
    }
    live::signals::install().map_err(CmdError::Runtime)?;
    let ring = FrameRing::new(format, queue + 1, pacing.overflow());
    let settings = CaptureSettings {
        frames,
        pacing,
        auto: auto_exposure(auto_limits, &format),
        strobe: strobe_line,
    };
    eprintln!(
        "mesopic: run {label} {}x{} -> {}{}, {frames} frames{}",
        format.width,
        format.height,
        display_text.value,
        record
            .as_ref()
            .map_or(String::new(), |s| format!(" (recording {})", s.value)),
        button_cfg.as_ref().map_or(String::new(), |b| format!(
            "; buttons on {}: {}",
            b.chip.display(),
            b.lines
                .iter()
                .map(|(role, l)| format!("{} line {l}", buttons::role_name(*role)))
                .collect::<Vec<_>>()
                .join(", ")
        ))
    );
    let counters = live::LiveCounters::default();
    let mut latency = Latency::new();
    let mut clock = StatusClock::new();
    let mut processed = 0u64;
    let mut allocs = live::AllocMeter::default();
    let capture = live::run(&mut source, &ring, settings, &counters, |slot| {
        // The buttons act before the frame: a reset or a mode shows on this frame, a clip
        // started holds it.
        if let Some(c) = controls.as_mut() {
            c.step(&mut engine, &mut clips)?;
        }
        let t0 = Instant::now();
        let report = engine.process(&slot.buf, &slot.info)?;
        let t1 = Instant::now();
        sink.write(engine.output())?;
        if let Some(d) = sink_delay {
            std::thread::sleep(d);
        }
        let sink_ms = t1.elapsed().as_secs_f64() * 1e3;
        latency.add(slot.captured.elapsed());
        processed += 1;
        // A failed recording (disk full, file-size limit) stops the recording, never the
        // display: the writer has already cut the clip back to its last complete chunk.
        if clips.is_recording() {
            let total_ms = (t1 - t0).as_secs_f64() * 1e3;
            let t = setup::telemetry(
                &slot.info,
                &report,
                ring.dropped(),
                &[("process", total_ms), ("sink", sink_ms)],
            );
            clips.write(&slot.buf, &slot.info, engine.output(), &t);
        }
        allocs.frame(processed);
        if let Some((t, fps_now)) = clock.due(processed) {
            let (mean, max) = latency.take_window();
            // With buttons: the rendering mode and the clip being recorded.
            let controls_status = match (&controls, clips.recording()) {
                (None, _) => String::new(),
                (Some(_), rec) => format!(
                    ", {}{}",
                    engine.mode().name(),
                    rec.map_or(String::new(), |(p, n)| format!(
                        ", recording {} ({n} frames)",
                        p.display()
                    ))
                ),
            };
            eprintln!(
                "mesopic: {t:.1} s: frame {processed}, {fps_now:.1} fps, latency {mean:.0} ms \
                 (max {max:.0}), dropped {}, viewer l = ({:.3e} cd/m^2, {:.3e} scot), goal \
                 ({:.3e}, {:.3e}), {} exposures{controls_status}",
                ring.dropped(),
                report.state.cones,
                report.state.rods,
                report.goal.cones,
                report.goal.rods,
                report.exposures
            );
        }
        Ok(())
    });
    // Read before the sinks and the recording finish: writing a clip's summary allocates,
    // once per clip, and is not a per-frame cost.
    let allocations_per_frame = allocs.per_frame();
    // Finish the sinks and the recording whatever happened, then report.
    let sink_done = sink.finish();
    let was_recording = clips.is_recording();
    let rec_done = clips.stop();
    if let (true, Ok(Some((p, n)))) = (record_button && was_recording, &rec_done) {
        eprintln!("mesopic: recording finished: {} ({n} frames)", p.display());
    }
    let capture = capture?;
    sink_done?;
    // After a failed recording its error is the run's (exit 1), reported after the summary.
    let record_error = clips.failure().cloned();
    let recorded = match (&record_error, record.is_some() || record_button) {
        (Some(_), _) | (None, false) => None,
        (None, true) => {
            rec_done?;
            Some(clips.finished().iter().map(|(_, n)| n).sum::<u64>())
        }
    };
    if let Some(w) = &capture.warning {
        eprintln!("mesopic: warning: {w}");
    }
    let secs = clock.elapsed_s();
    let dropped = ring.dropped();
    let last = engine.last().copied();
    let (lc, lr) = last.map_or((f64::NAN, f64::NAN), |r| (r.state.cones, r.state.rods));
    let (gc, gr) = last.map_or((f64::NAN, f64::NAN), |r| (r.goal.cones, r.goal.rods));
    let (lat_mean, lat_max) = latency.mean_max_ms();
    if args.json {
        let j = serde_json::json!({
            "source": label,
            "width": ow,
            "height": oh,
            "captured": capture.captured,
            "processed": processed,
            "dropped": dropped,
            "source_dropped": capture.source_dropped,
            "skipped": capture.skipped,
            "displayed": sink.frames(),
            "recorded": recorded,
            "ended": capture.ended.name(),
            "seconds": secs,
            "fps": processed as f64 / secs.max(1e-9),
            "latency": latency_json(&latency),
            "queue_slots": ring.slots(),
            "queue_high_water": ring.high_water(),
            "bracket_changes": capture.bracket_changes,
            "reconnects": capture.reconnects,
            "l_cones": lc,
            "l_rods": lr,
            "goal_cones": gc,
            "goal_rods": gr,
            "rebuilds": engine.rebuilds(),
            "clips": clips
                .finished()
                .iter()
                .map(|(p, n)| serde_json::json!({"path": p.display().to_string(), "frames": n}))
                .collect::<Vec<_>>(),
            "strobe": capture.strobe.map(|(pulses, skipped)| {
                serde_json::json!({"pulses": pulses, "skipped": skipped})
            }),
            "presses": controls.as_ref().map(|c| {
                let p = c.presses();
                serde_json::json!({"record": p.record, "reset": p.reset, "mode": p.mode})
            }),
            "allocations_per_frame": allocations_per_frame,
        });
        println!("{j}");
    }
    eprintln!(
        "mesopic: {processed} of {} frames {ow}x{oh} from {label} -> {} ({} written{}) in \
         {secs:.1} s ({:.1} fps), {dropped} dropped behind the pipeline, {} lost by the \
         source, latency {lat_mean:.0} ms mean, {lat_max:.0} ms max; stopped by {}; viewer l = \
         ({lc:.3e}, {lr:.3e})",
        capture.captured,
        display_text.value,
        sink.frames(),
        recorded.map_or(String::new(), |n| format!(", {n} recorded")),
        processed as f64 / secs.max(1e-9),
        capture.source_dropped + capture.skipped,
        capture.ended.name(),
    );
    match record_error {
        Some(e) => Err(CmdError::Runtime(format!(
            "the recording stopped early: {e} (the clip keeps every frame up to its last \
             complete chunk)"
        ))),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sources_parse_or_explain() {
        assert_eq!(
            parse_source("sim:dark-room").unwrap(),
            SourceSpec::Sim(Scenario::DarkRoom)
        );
        assert_eq!(
            parse_source("clip:a/b.mcap").unwrap(),
            SourceSpec::Clip("a/b.mcap".into())
        );
        // Each camera scheme is refused, naming its cargo feature, in a binary built without it.
        let schemes = [
            ("aravis:127.0.0.1", cfg!(feature = "aravis")),
            ("v4l2:/dev/video0", cfg!(feature = "v4l2")),
            ("libcamera:0", cfg!(feature = "libcamera")),
        ];
        for s in schemes.iter().filter(|(_, built)| !built).map(|(s, _)| *s) {
            let e = parse_source(s).unwrap_err();
            assert_eq!(e.exit_code(), 2);
            assert!(e.to_string().contains("cargo feature"), "{e}");
        }
        for s in ["sim:nope", "http://x", "dark-room", "clip:"] {
            assert_eq!(parse_source(s).unwrap_err().exit_code(), 2, "{s}");
        }
    }

    #[test]
    fn brackets_parse_or_explain() {
        assert_eq!(parse_bracket("auto").unwrap(), BracketChoice::Auto);
        assert_eq!(parse_bracket(" oracle").unwrap(), BracketChoice::Oracle);
        match parse_bracket("0.05, 0.4,3").unwrap() {
            BracketChoice::Fixed(b) => {
                let e: Vec<f64> = b.entries().iter().map(|e| e.exposure_s).collect();
                assert_eq!(e, [0.05, 0.4, 3.0]);
            }
            other => panic!("a fixed bracket expected, got {other:?}"),
        }
        let nine = ["0.01"; 9].join(",");
        for bad in ["", "0.1,-1", "x", "0.1,0.1", "0", "0.01,0", nine.as_str()] {
            assert_eq!(parse_bracket(bad).unwrap_err().exit_code(), 2, "{bad}");
        }
    }

    #[test]
    fn counts_and_paces_parse_or_explain() {
        assert_eq!(parse_count("--frames", " 12", 100).unwrap(), 12);
        for bad in ["0", "-1", "101", "1.5", ""] {
            let e = parse_count("--frames", bad, 100).unwrap_err();
            assert!(e.to_string().starts_with("--frames"), "{e}");
        }
        assert!(parse_pace("realtime").unwrap());
        assert!(!parse_pace("fast").unwrap());
        assert!(parse_pace("slow").is_err());
    }
}
