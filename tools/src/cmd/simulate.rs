//! `mesopic simulate`: films a scenario with the virtual RGBP camera into an MCAP clip (raw
//! frames plus the scene's ground truth). Bad options are one line on stderr and exit code 2.

use crate::error::CmdError;
use clap::Args;
use mesopic_platform::recording::{ClipWriter, RecordingOptions, SceneTruth};
use mesopic_platform::virtual_camera::scenario::{Illuminant, Scenario};
use mesopic_platform::virtual_camera::{
    CameraMotion, ExposureMode, VirtualCamera, VirtualCameraConfig, MIN_EXPOSURE_S,
};
use mesopic_platform::{BracketEntry, BracketSchedule, FrameInfo, FrameSource, RawFrameBuf};
use std::collections::BTreeMap;
use std::io::IsTerminal;
use std::path::PathBuf;
use std::time::Instant;

/// Frame buffers in flight between the camera and the writer thread: one being rendered, one
/// being written, one queued.
const BUFFERS: usize = 3;

/// Most frames one clip may hold: 10 million frames is days of video, more is a typo.
const MAX_FRAMES: f64 = 1e7;

/// Arguments of `mesopic simulate`.
#[derive(Debug, Clone, Args)]
#[command(
    after_help = "Examples:\n  mesopic simulate --scenario dark-room --out dark.mcap\n  \
    mesopic simulate --scenario chart --luminance 0.05 --illuminant 4100K --out chart.mcap \
    --duration 2 --bracket 0.01,0.08\n  \
    mesopic simulate --scenario moonlight --size 660x368 --fps 30 --out moon.mcap"
)]
pub struct SimulateArgs {
    /// dark-room (sunlight then a candle-lit room, 40 min), balcony (dim room then daylight),
    /// sunset (2 h of dusk, timelapse), moonlight (4100 K with people walking), chart (static).
    #[arg(long, value_name = "SCENARIO")]
    pub scenario: String,
    /// The clip to write (.mcap).
    #[arg(long, value_name = "CLIP.mcap")]
    pub out: PathBuf,
    /// Scene seconds to film (default: the whole story of the scenario).
    #[arg(long, value_name = "S", allow_hyphen_values = true)]
    pub duration: Option<String>,
    /// Frames per second of the clip.
    #[arg(
        long,
        value_name = "F",
        default_value = "10",
        allow_hyphen_values = true
    )]
    pub fps: String,
    /// Sensor size, multiples of 4.
    #[arg(long, value_name = "WxH", default_value = "1320x736")]
    pub size: String,
    /// Exposure times in seconds, cycled one per frame (e.g. 0.001,0.008,0.064); auto (the
    /// auto-bracket controller, from the frames' statistics; with --gain, the oracle); or
    /// oracle (a bracket that follows the scene's known luminance).
    #[arg(long, value_name = "E1,E2,..|auto|oracle", default_value = "auto")]
    pub bracket: String,
    /// Analogue gain of every exposure (default: 1, or what auto chooses).
    #[arg(long, value_name = "G", allow_hyphen_values = true)]
    pub gain: Option<String>,
    /// Noise seed: the same seed gives the same clip.
    #[arg(
        long,
        value_name = "N",
        default_value = "1",
        allow_hyphen_values = true
    )]
    pub seed: String,
    /// Scene seconds per clip second (default: 60 for dark-room, 120 for sunset, else 1).
    #[arg(long, value_name = "K", allow_hyphen_values = true)]
    pub time_scale: Option<String>,
    /// chart: the white luminance, cd/m^2.
    #[arg(
        long,
        value_name = "CD",
        default_value = "100",
        allow_hyphen_values = true
    )]
    pub luminance: String,
    /// chart: the light: d65, a, planck:T or a temperature like 4100K.
    #[arg(long, value_name = "ILLUMINANT", default_value = "d65")]
    pub illuminant: String,
    /// Camera motion: none, shake[:PX], pan[:PX].
    #[arg(long, value_name = "MOTION", default_value = "none")]
    pub camera_motion: String,
    /// Fraction of pixels stuck at 0 or white in each frame.
    #[arg(
        long,
        value_name = "F",
        default_value = "0",
        allow_hyphen_values = true
    )]
    pub salt_pepper: String,
    /// Close the MCAP chunk and flush every N frames (a crash loses at most N frames).
    #[arg(long, value_name = "N", default_value = "10")]
    pub flush_every: String,
}

fn number(what: &str, text: &str) -> Result<f64, CmdError> {
    text.trim()
        .parse::<f64>()
        .ok()
        .filter(|v| v.is_finite())
        .ok_or_else(|| CmdError::Usage(format!("{what} {text:?}: expected a number")))
}

fn positive(what: &str, text: &str) -> Result<f64, CmdError> {
    let v = number(what, text)?;
    if v <= 0.0 {
        return Err(CmdError::Usage(format!(
            "{what} {text:?}: expected a positive number"
        )));
    }
    Ok(v)
}

/// Parses `WxH`.
pub fn parse_size(text: &str) -> Result<(usize, usize), CmdError> {
    let bad = || {
        CmdError::Usage(format!(
            "--size {text:?}: expected WIDTHxHEIGHT in photosites, e.g. 1320x736"
        ))
    };
    let (w, h) = text.trim().split_once(['x', 'X']).ok_or_else(bad)?;
    let w = w.trim().parse::<usize>().map_err(|_| bad())?;
    let h = h.trim().parse::<usize>().map_err(|_| bad())?;
    if w == 0 || h == 0 || w % 4 != 0 || h % 4 != 0 {
        return Err(CmdError::Usage(format!(
            "--size {text}: width and height must each be a positive multiple of 4 (the CFA tile)"
        )));
    }
    Ok((w, h))
}

/// Parses `E1,E2,..` (seconds) or `auto`.
fn parse_bracket(text: &str, gain: f64) -> Result<ExposureMode, CmdError> {
    if matches!(text.trim(), "auto" | "oracle") {
        return Ok(ExposureMode::Auto);
    }
    let mut entries = Vec::new();
    for part in text.split(',') {
        let e = positive("--bracket exposure", part)?;
        entries.push(BracketEntry {
            exposure_s: e,
            gain,
        });
    }
    let b =
        BracketSchedule::new(&entries).map_err(|e| CmdError::Usage(format!("--bracket: {e}")))?;
    Ok(ExposureMode::Fixed(b))
}

/// A progress line on a terminal, nothing otherwise.
struct Progress {
    tty: bool,
    start: Instant,
    last: Instant,
}

impl Progress {
    fn new() -> Progress {
        Progress {
            tty: std::io::stderr().is_terminal(),
            start: Instant::now(),
            last: Instant::now(),
        }
    }

    fn update(&mut self, done: u64, total: u64) {
        if !self.tty || (self.last.elapsed().as_millis() < 200 && done < total) {
            return;
        }
        self.last = Instant::now();
        let el = self.start.elapsed().as_secs_f64();
        let fps = done as f64 / el.max(1e-9);
        let left = (total - done) as f64 / fps.max(1e-9);
        let width = 30;
        let filled = (done as usize * width) / (total.max(1) as usize);
        eprint!(
            "\r[{}{}] {done}/{total} frames, {fps:.1} fps, {left:.0} s left ",
            "#".repeat(filled),
            ".".repeat(width - filled)
        );
        if done == total {
            eprintln!();
        }
    }
}

pub fn run(args: &SimulateArgs) -> Result<(), CmdError> {
    let usage = CmdError::Usage;
    let luminance = positive("--luminance", &args.luminance)?;
    let illuminant =
        Illuminant::parse(&args.illuminant).map_err(|e| usage(format!("--illuminant: {e}")))?;
    let scenario = Scenario::parse(args.scenario.trim(), luminance, illuminant)
        .map_err(|e| usage(format!("--scenario: {e}")))?;
    let (width, height) = parse_size(&args.size)?;
    let fps = positive("--fps", &args.fps)?;
    let time_scale = match &args.time_scale {
        Some(t) => positive("--time-scale", t)?,
        None => scenario.default_time_scale(),
    };
    let duration = match &args.duration {
        Some(d) => positive("--duration", d)?,
        None => scenario.default_duration_s(),
    };
    let gain = match &args.gain {
        Some(g) => Some(positive("--gain", g)?),
        None => None,
    };
    let exposure = parse_bracket(&args.bracket, gain.unwrap_or(1.0))?;
    // `auto`: the auto-bracket controller steers a fixed bracket from the frames (its first
    // bracket is programmed before the first frame); `oracle`: the camera's own.
    let controlled = args.bracket.trim() == "auto" && gain.is_none();
    let exposure = if controlled {
        ExposureMode::Fixed(BracketSchedule::single(1e-3, 1.0).expect("a valid exposure"))
    } else {
        exposure
    };
    let seed = args.seed.trim().parse::<u64>().map_err(|_| {
        usage(format!(
            "--seed {:?}: expected a whole number >= 0",
            args.seed
        ))
    })?;
    let motion = CameraMotion::parse(args.camera_motion.trim())
        .map_err(|e| usage(format!("--camera-motion: {e}")))?;
    let salt = number("--salt-pepper", &args.salt_pepper)?;
    let flush_every = args.flush_every.trim().parse::<u32>().map_err(|_| {
        usage(format!(
            "--flush-every {:?}: expected a whole number of frames",
            args.flush_every
        ))
    })?;
    let frames_f = (duration * fps / time_scale).round();
    if frames_f < 1.0 {
        return Err(usage(format!(
            "--duration {duration} s at {fps} fps and time scale {time_scale} gives no frame"
        )));
    }
    if frames_f > MAX_FRAMES {
        return Err(usage(format!(
            "--duration {duration} s at {fps} fps and time scale {time_scale} is {frames_f:.0} \
             frames; at most {MAX_FRAMES:.0}"
        )));
    }
    let frames = frames_f as u64;
    let config = VirtualCameraConfig {
        width,
        height,
        fps,
        time_scale,
        seed,
        exposure,
        salt_and_pepper: salt,
        motion,
        ..VirtualCameraConfig::new(scenario)
    };
    config
        .validate()
        .map_err(|e| usage(format!("{}: {e}", args.scenario)))?;
    let started = Instant::now();
    let mut cam = VirtualCamera::new(config).map_err(|e| usage(e.to_string()))?;
    if let (Some(g), ExposureMode::Auto) = (gain, exposure) {
        cam.set_gain(g).map_err(|e| usage(format!("--gain: {e}")))?;
    }
    let limits = (
        MIN_EXPOSURE_S,
        cam.config().max_exposure_s().max(MIN_EXPOSURE_S),
    );
    let mut auto = controlled
        .then(|| crate::cmd::run::auto_exposure(Some(limits), &cam.format()))
        .flatten();
    if let Some(a) = auto.as_mut() {
        a.start(&mut cam)
            .map_err(|e| CmdError::Runtime(format!("auto bracket: {e}")))?;
    }
    let mut meta = BTreeMap::new();
    meta.insert("generator".to_string(), "mesopic simulate".to_string());
    meta.insert("scenario".to_string(), scenario.name().to_string());
    meta.insert("seed".to_string(), seed.to_string());
    meta.insert("fps".to_string(), fps.to_string());
    meta.insert("time_scale".to_string(), time_scale.to_string());
    meta.insert("duration_s".to_string(), duration.to_string());
    meta.insert("bracket".to_string(), args.bracket.trim().to_string());
    meta.insert(
        "camera_motion".to_string(),
        args.camera_motion.trim().to_string(),
    );
    if let Scenario::Chart {
        luminance_cd_m2,
        illuminant,
    } = scenario
    {
        meta.insert("luminance_cd_m2".to_string(), luminance_cd_m2.to_string());
        meta.insert("illuminant".to_string(), illuminant.name());
    }
    let options = RecordingOptions {
        flush_every_frames: flush_every,
        scene: true,
        metadata: meta,
        ..RecordingOptions::default()
    };
    let mut writer = ClipWriter::create(&args.out, cam.format(), &options).map_err(|e| {
        if e.is_bad_input() {
            usage(e.to_string())
        } else {
            CmdError::Runtime(e.to_string())
        }
    })?;
    // Rendering and writing overlap: a writer thread encodes and writes frame n while the
    // camera renders frame n + 1. Buffers circulate through two bounded channels, so nothing
    // is allocated per frame.
    let render_start = Instant::now();
    let mut progress = Progress::new();
    let (to_writer, from_camera) =
        std::sync::mpsc::sync_channel::<(RawFrameBuf, FrameInfo, SceneTruth)>(BUFFERS);
    let (to_camera, from_writer) = std::sync::mpsc::sync_channel::<RawFrameBuf>(BUFFERS);
    for _ in 0..BUFFERS {
        to_camera
            .send(RawFrameBuf::new(cam.format()))
            .expect("the receiver is alive");
    }
    let writer_thread = std::thread::spawn(move || -> Result<ClipWriter, String> {
        for (buf, info, truth) in from_camera {
            writer.write_raw(&buf, &info).map_err(|e| e.to_string())?;
            writer.write_scene(&truth).map_err(|e| e.to_string())?;
            // The camera may have stopped early on an error: then nobody takes the buffer back.
            let _ = to_camera.send(buf);
        }
        Ok(writer)
    });
    let (mut min_e, mut max_e) = (f64::INFINITY, 0.0f64);
    let mut failure = None;
    for i in 0..frames {
        let Ok(mut buf) = from_writer.recv() else {
            break; // The writer stopped: its error is reported below.
        };
        let info = match cam.next_frame(&mut buf) {
            Ok(info) => info,
            Err(e) => {
                failure = Some(CmdError::Runtime(format!("virtual camera: {e}")));
                break;
            }
        };
        if let Some(a) = auto.as_mut() {
            if let Err(e) = a.after_frame(&mut cam, &buf, &info) {
                failure = Some(CmdError::Runtime(format!("auto bracket: {e}")));
                break;
            }
        }
        min_e = min_e.min(info.meta.exposure_s);
        max_e = max_e.max(info.meta.exposure_s);
        if to_writer.send((buf, info, *cam.truth())).is_err() {
            break;
        }
        progress.update(i + 1, frames);
    }
    drop(to_writer);
    let writer = writer_thread
        .join()
        .map_err(|_| CmdError::Runtime("the clip writer thread panicked".into()))?
        .map_err(CmdError::Runtime)?;
    if let Some(e) = failure {
        return Err(e);
    }
    writer
        .finish()
        .map_err(|e| CmdError::Runtime(e.to_string()))?;
    let secs = render_start.elapsed().as_secs_f64();
    let clip_s = frames as f64 / fps;
    eprintln!(
        "mesopic: {} {width}x{height}, {frames} frames ({clip_s:.1} s at {fps} fps, {:.0} s of \
         scene), exposures {min_e:.3e}..{max_e:.3e} s -> {} in {:.1} s ({:.1} fps, {:.1}x real \
         time; scene rendered in {:.2} s)",
        scenario.name(),
        duration,
        args.out.display(),
        started.elapsed().as_secs_f64(),
        frames as f64 / secs.max(1e-9),
        clip_s / secs.max(1e-9),
        (render_start - started).as_secs_f64()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_and_brackets_parse_or_explain() {
        assert_eq!(parse_size("1320x736").unwrap(), (1320, 736));
        assert_eq!(parse_size(" 64X48 ").unwrap(), (64, 48));
        assert!(parse_size("1320")
            .unwrap_err()
            .to_string()
            .contains("WIDTHxHEIGHT"));
        assert!(parse_size("ax4").is_err());
        match parse_bracket("0.001,0.008", 2.0).unwrap() {
            ExposureMode::Fixed(b) => {
                assert_eq!(b.len(), 2);
                assert_eq!(b.entries()[1].exposure_s, 0.008);
                assert_eq!(b.entries()[1].gain, 2.0);
            }
            ExposureMode::Auto => panic!("fixed expected"),
        }
        assert_eq!(parse_bracket("auto", 1.0).unwrap(), ExposureMode::Auto);
        assert!(parse_bracket("0.01,-1", 1.0).is_err());
        assert!(parse_bracket("", 1.0).is_err());
    }
}
