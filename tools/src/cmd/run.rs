//! `mesopic run`: the live loop, source -> pipeline -> sink, with a once-per-second status line
//! (frames, fps, the viewer's adaptation state) on stderr (cli.md).
//!
//! With no options it films the virtual camera's `dark-room` scenario (the paper's Figure 8:
//! sunlight, then a candle-lit room) at 660x368, 10 fps and the scenario's 60x timelapse, for
//! [`DEFAULT_FRAMES`] frames: 1 minute of sun and 8 minutes in the room, long enough to see
//! the room go dark at the step and the cones recover, and writes PNG frames to
//! `./mesopic-out/`. Sources: `sim:SCENARIO` and `clip:PATH`; the camera schemes `aravis:`,
//! `v4l2:` and `libcamera:` belong to backends behind cargo features that this binary was
//! not built with (exit 2). This first version runs capture and processing in one thread (no
//! queue and no dropping yet).

use std::path::PathBuf;
use std::time::Instant;

use clap::Args;
use mesopic_platform::recording::{self, ClipReader};
use mesopic_platform::virtual_camera::scenario::{Illuminant, Scenario};
use mesopic_platform::virtual_camera::{ExposureMode, VirtualCamera, VirtualCameraConfig};
use mesopic_platform::{
    BracketEntry, BracketSchedule, ErrorKind, FrameSource, RawFrameBuf, SourceError,
};

use super::process::{clip_error, nominal_fps, positive};
use super::simulate::parse_size;
use crate::error::CmdError;
use crate::setup::{self, Engine, EngineSpec};
use crate::sinks::{self, Chroma, SinkSpec};

/// Frames of the default run: 9 s of video, 9 minutes of the dark room at its 60x timelapse.
pub const DEFAULT_FRAMES: &str = "90";

/// Most frames one run may be asked for (there is no "forever" yet): 10 million frames is
/// days of video, more is a typo.
const MAX_FRAMES: u64 = 10_000_000;

/// Seconds between status lines.
const STATUS_EVERY_S: f64 = 1.0;

/// White luminance of the `chart` scenario when run live: an office-lit chart.
const CHART_CD_M2: f64 = 100.0;

/// Arguments of `mesopic run`.
#[derive(Debug, Clone, Args)]
#[command(after_help = "Examples:\n  mesopic run\n  \
    mesopic run --source sim:moonlight --display y4m:- | mpv -\n  \
    mesopic run --source clip:dark.mcap --display png:frames/ --frames 30")]
pub struct RunArgs {
    /// sim:SCENARIO (dark-room, balcony, sunset, moonlight, chart) or clip:PATH.mcap; aravis:,
    /// v4l2: and libcamera: need a binary built with their cargo feature.
    #[arg(long, default_value = "sim:dark-room", value_name = "SOURCE")]
    pub source: String,
    /// y4m:- (stdout), y4m:FILE, png:DIR or none.
    #[arg(long, default_value = "png:./mesopic-out/", value_name = "SINK")]
    pub display: String,
    /// Frames to run (a clip stops at its end).
    #[arg(long, default_value = DEFAULT_FRAMES, value_name = "N")]
    pub frames: String,
    /// sim: sensor size (multiples of 4).
    #[arg(long, default_value = "660x368", value_name = "WxH")]
    pub size: String,
    /// sim: frames per second.
    #[arg(long, default_value = "10", value_name = "F")]
    pub fps: String,
    /// sim: scene seconds per video second (default: the scenario's, 60 for dark-room).
    #[arg(long, value_name = "K")]
    pub time_scale: Option<String>,
    /// sim: exposure times in seconds cycled one per frame (e.g. 0.05,0.4,3), or auto (the
    /// virtual camera's oracle bracket, which follows the scene's known luminance).
    #[arg(long, default_value = "auto", value_name = "E1,E2,..|auto")]
    pub bracket: String,
    /// sim: noise seed.
    #[arg(long, default_value = "1", value_name = "N")]
    pub seed: String,
    /// Calibration TOML (default: the simulated sensor's for the virtual camera and clips
    /// made by `mesopic simulate`, else the shipped Kodak TRUESENSE + Apple display pair).
    #[arg(long, value_name = "C.toml")]
    pub calibration: Option<PathBuf>,
    /// full, photopic or scotopic.
    #[arg(long, default_value = "full", value_name = "MODE")]
    pub mode: String,
    /// The viewer at the first frame: adapted-to:CD[:R], state:CONES,RODS or goal.
    #[arg(long, default_value = "goal", value_name = "START")]
    pub start: String,
    /// Photopic rendering on the left of the model's.
    #[arg(long)]
    pub side_by_side: bool,
    /// Y4M chroma: 444 or 420jpeg.
    #[arg(long, default_value = "444", value_name = "444|420jpeg")]
    pub chroma: String,
    /// Worker threads (default: all cores).
    #[arg(long, value_name = "N")]
    pub threads: Option<usize>,
}

/// A parsed `--source`.
#[derive(Debug, Clone, PartialEq)]
pub enum SourceSpec {
    Sim(Scenario),
    Clip(PathBuf),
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

/// Parses `--bracket E1,E2,..|auto` (seconds, unity gain).
pub fn parse_bracket(text: &str) -> Result<ExposureMode, CmdError> {
    if text.trim() == "auto" {
        return Ok(ExposureMode::Auto);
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
    Ok(ExposureMode::Fixed(b))
}

pub fn run(args: &RunArgs) -> Result<(), CmdError> {
    let usage = CmdError::Usage;
    let source = parse_source(&args.source)?;
    let display = SinkSpec::parse_display(&args.display)?;
    let frames: u64 = args
        .frames
        .trim()
        .parse()
        .ok()
        .filter(|n| (1..=MAX_FRAMES).contains(n))
        .ok_or_else(|| {
            usage(format!(
                "--frames {:?}: expected a whole number from 1 to {MAX_FRAMES}",
                args.frames
            ))
        })?;
    let mode = setup::parse_mode(&args.mode)?;
    let start = setup::parse_start(&args.start)?;
    let chroma = Chroma::parse(&args.chroma)?;
    let threads = setup::threads(args.threads)?;

    // The virtual camera's frames unless a clip says otherwise (set below).
    let mut origin = setup::FrameOrigin::SimulatedSensor;
    let (mut src, fps, label): (Box<dyn FrameSource<Error = SourceError>>, f64, String) =
        match &source {
            SourceSpec::Sim(scenario) => {
                let (width, height) = parse_size(&args.size)?;
                let fps = positive("--fps", &args.fps)?;
                let time_scale = match &args.time_scale {
                    Some(t) => positive("--time-scale", t)?,
                    None => scenario.default_time_scale(),
                };
                let seed = args.seed.trim().parse::<u64>().map_err(|_| {
                    usage(format!("--seed {:?}: expected a whole number", args.seed))
                })?;
                let exposure = parse_bracket(&args.bracket)?;
                let config = VirtualCameraConfig {
                    exposure,
                    width,
                    height,
                    fps,
                    time_scale,
                    seed,
                    ..VirtualCameraConfig::new(*scenario)
                };
                config
                    .validate()
                    .map_err(|e| usage(format!("--source {}: {e}", args.source)))?;
                let cam = VirtualCamera::new(config).map_err(|e| usage(e.to_string()))?;
                (Box::new(cam), fps, format!("sim:{}", scenario.name()))
            }
            SourceSpec::Clip(path) => {
                let pre = recording::inspect(path).map_err(clip_error)?;
                origin = setup::FrameOrigin::of_clip(&pre.metadata);
                let reader = ClipReader::open(path).map_err(clip_error)?;
                (
                    Box::new(reader),
                    nominal_fps(&pre),
                    format!("clip:{}", path.display()),
                )
            }
        };
    let calibration = setup::load_calibration(args.calibration.as_deref(), origin)?;
    let format = src.format();
    let mut buf = RawFrameBuf::new(format);
    let spec = EngineSpec {
        calibration,
        mode,
        start,
        // Sources deliver their own clock (the virtual camera's is scene time already).
        time_scale: 1.0,
        side_by_side: args.side_by_side,
        threads,
    };
    let mut engine =
        Engine::new(spec, format).map_err(|e| CmdError::Usage(format!("{label}: {e}")))?;
    let mut sink = sinks::open(
        &display,
        engine.out_width(),
        engine.out_height(),
        fps,
        chroma,
    )?;
    eprintln!(
        "mesopic: run {label} {}x{} -> {}, {frames} frames",
        format.width, format.height, args.display
    );
    let started = Instant::now();
    let mut last_status = Instant::now();
    let (mut done, mut skipped, mut since) = (0u64, 0u64, 0u64);
    let mut first_ts = None;
    while done < frames {
        let info = match src.next_frame(&mut buf) {
            Ok(info) => info,
            Err(e) => match mesopic_platform::Error::kind(&e) {
                ErrorKind::EndOfStream => {
                    if e.to_string().contains("truncated") {
                        eprintln!("mesopic: warning: {e}");
                    }
                    break;
                }
                ErrorKind::FrameIncomplete | ErrorKind::Timeout => {
                    skipped += 1;
                    continue;
                }
                _ => return Err(CmdError::Runtime(format!("{label}: {e}"))),
            },
        };
        let t0 = *first_ts.get_or_insert(info.meta.timestamp_ns);
        let report = engine.process(&buf, &info)?;
        sink.write(engine.output())?;
        done += 1;
        since += 1;
        let dt = last_status.elapsed().as_secs_f64();
        if dt >= STATUS_EVERY_S {
            eprintln!(
                "mesopic: frame {done}/{frames}, t = {:.1} s, {:.1} fps, viewer l = ({:.3e} \
                 cd/m^2, {:.3e} scot), goal ({:.3e}, {:.3e}), drops {}",
                info.meta.timestamp_ns.saturating_sub(t0) as f64 * 1e-9,
                since as f64 / dt,
                report.state.cones,
                report.state.rods,
                report.goal.cones,
                report.goal.rods,
                src.stats().dropped + skipped
            );
            last_status = Instant::now();
            since = 0;
        }
    }
    sink.finish()?;
    let secs = started.elapsed().as_secs_f64();
    let (lc, lr) = engine
        .last()
        .map_or((f64::NAN, f64::NAN), |r| (r.state.cones, r.state.rods));
    eprintln!(
        "mesopic: {done} frames {}x{} from {label} -> {} ({} written) in {secs:.1} s ({:.1} \
         fps), viewer l = ({lc:.3e}, {lr:.3e}), {} dropped, {} window resets for a new \
         bracket",
        engine.out_width(),
        engine.out_height(),
        args.display,
        sink.frames(),
        done as f64 / secs.max(1e-9),
        src.stats().dropped + skipped,
        engine.rebuilds()
    );
    Ok(())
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
        for s in ["aravis:127.0.0.1", "v4l2:/dev/video0", "libcamera:0"] {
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
        assert_eq!(parse_bracket("auto").unwrap(), ExposureMode::Auto);
        match parse_bracket("0.05, 0.4,3").unwrap() {
            ExposureMode::Fixed(b) => {
                let e: Vec<f64> = b.entries().iter().map(|e| e.exposure_s).collect();
                assert_eq!(e, [0.05, 0.4, 3.0]);
            }
            ExposureMode::Auto => panic!("a fixed bracket expected"),
        }
        let nine = ["0.01"; 9].join(",");
        for bad in ["", "0.1,-1", "x", "0.1,0.1", nine.as_str()] {
            assert_eq!(parse_bracket(bad).unwrap_err().exit_code(), 2, "{bad}");
        }
    }
}
