//! `mesopic process`: a recorded clip through the pipeline, frame by frame over the clip's own
//! timestamps, into a folder of PNG frames, a Y4M stream, or an MCAP clip (cli.md): processed
//! frames (`foxglove.RawImage`) and per-frame telemetry (the viewer's state and goal, saturated
//! pixels, stage times, drops) with the raw frames copied through and the clip's metadata kept.
//!
//! The clip is read twice: a header-only pass ([`recording::inspect`], no pixels decoded)
//! gives the frame count (for the progress line), the bracket length and the nominal frame
//! rate, from the sequence numbers over the timestamps, so a gap does not slow the Y4M clock;
//! then the frames are decoded one by one into one buffer. A gap is one longer adaptation
//! step; a truncated clip is processed up to its last whole frame with a warning. Bad input is
//! one line on stderr and exit code 2.

use std::path::PathBuf;

use clap::Args;
use mesopic_platform::recording::{self, ClipError, ClipReader, ClipReport};
use mesopic_platform::RawFrameBuf;

use crate::error::CmdError;
use crate::setup::{self, Engine, EngineSpec, Progress};
use crate::sinks::{self, Chroma, McapRecorder, SinkSpec};

/// Frame rate assumed for a clip of one frame with no `fps` in its metadata: the virtual
/// camera's default rate.
const FALLBACK_FPS: f64 = 10.0;

/// Arguments of `mesopic process`.
#[derive(Debug, Clone, Args)]
#[command(
    after_help = "Examples:\n  mesopic process dark.mcap --out frames/\n  \
    mesopic process dark.mcap --out dark.y4m --start adapted-to:1e4 --side-by-side\n  \
    mesopic process moon.mcap --out - | ffplay -"
)]
pub struct ProcessArgs {
    /// The clip (.mcap with a /mesopic/raw channel).
    #[arg(value_name = "CLIP.mcap")]
    pub clip: PathBuf,
    /// DIR/ for PNG frames (DIR/frame_000000.png, ...), OUT.y4m for a Y4M stream, - for Y4M
    /// on stdout, OUT.mcap for a clip of processed frames and telemetry (raw frames copied).
    #[arg(long, value_name = "DIR/|OUT.y4m|OUT.mcap")]
    pub out: PathBuf,
    /// Calibration TOML (default: the simulated sensor's for clips made by `mesopic simulate`,
    /// else the shipped Kodak TRUESENSE + Apple display pair).
    #[arg(long, value_name = "C.toml")]
    pub calibration: Option<PathBuf>,
    /// full: cones and rods (the model); photopic: cones only; scotopic: rods only.
    #[arg(long, default_value = "full", value_name = "MODE")]
    pub mode: String,
    /// The paper's "compress mesopic and scotopic values as done in Kirk et al." (section
    /// 6.1): off (the default), dim (the image dims by 0.25 decade per decade of adaptation
    /// below 3 cd/m^2), or dim:PHOTOPIC_CD:EXPONENT.
    #[arg(
        long,
        default_value = "off",
        value_name = "off|dim[:PHOTOPIC_CD:EXPONENT]"
    )]
    pub mesopic_compression: mesopic_pipeline::render::MesopicCompression,
    /// The viewer at the first frame: adapted-to:CD[:R] (a uniform field), state:CONES,RODS
    /// (thresholds), or goal (adapted to the first frame).
    #[arg(
        long,
        default_value = "goal",
        value_name = "adapted-to:CD|state:CONES,RODS",
        allow_hyphen_values = true
    )]
    pub start: String,
    /// Model seconds per clip second: the viewer adapts K times faster than the clip plays.
    #[arg(
        long,
        default_value = "1",
        value_name = "K",
        allow_hyphen_values = true
    )]
    pub time_scale: String,
    /// Put the photopic rendering (cones only) on the left of the model's.
    #[arg(long)]
    pub side_by_side: bool,
    /// Y4M chroma: 444 (full resolution) or 420jpeg.
    #[arg(long, default_value = "444", value_name = "444|420jpeg")]
    pub chroma: String,
    /// Print a summary (frames, size, rate, the viewer's final state) as JSON on stdout
    /// (not with --out -).
    #[arg(long)]
    pub json: bool,
    /// Worker threads (default: all cores).
    #[arg(long, value_name = "N")]
    pub threads: Option<usize>,
}

/// A clip error as a command error: bad input (exit 2) or a runtime failure (exit 1).
pub fn clip_error(e: ClipError) -> CmdError {
    if e.is_bad_input() {
        CmdError::Usage(e.to_string())
    } else {
        CmdError::Runtime(e.to_string())
    }
}

/// The clip's nominal playback rate: sequence numbers per second of timestamps (gaps do not
/// lower it), times the clip's `time_scale` metadata when it has one (a timelapse of the
/// virtual camera stamps its frames in scene time: 10 fps at 60x is one frame per 6 s of
/// timestamps, played at 10 fps); else the `fps` of its metadata, else [`FALLBACK_FPS`].
pub fn nominal_fps(r: &ClipReport) -> f64 {
    let meta = |key: &str| {
        r.metadata
            .get(key)
            .and_then(|f| f.trim().parse::<f64>().ok())
            .filter(|f| f.is_finite() && *f > 0.0)
    };
    if let (Some((s0, s1)), Some((t0, t1))) = (r.sequence_range, r.timestamp_range) {
        if s1 > s0 && t1 > t0 {
            let per_s = (s1 - s0) as f64 / ((t1 - t0) as f64 * 1e-9);
            return per_s * meta("time_scale").unwrap_or(1.0);
        }
    }
    meta("fps").unwrap_or(FALLBACK_FPS)
}

/// Parses a positive factor option.
pub fn positive(what: &str, text: &str) -> Result<f64, CmdError> {
    text.trim()
        .parse::<f64>()
        .ok()
        .filter(|v| v.is_finite() && *v > 0.0)
        .ok_or_else(|| CmdError::Usage(format!("{what} {text:?}: expected a positive number")))
}

pub fn run(args: &ProcessArgs) -> Result<(), CmdError> {
    let mode = setup::parse_mode(&args.mode)?;
    let start = setup::parse_start(&args.start)?;
    let time_scale = positive("--time-scale", &args.time_scale)?;
    let chroma = Chroma::parse(&args.chroma)?;
    let out = SinkSpec::parse_out(&args.out)?;
    if args.json && out == SinkSpec::Y4mStdout {
        return Err(CmdError::Usage(
            "--json with --out -: stdout carries the Y4M stream".into(),
        ));
    }
    let threads = setup::threads(args.threads)?;
    let pre = recording::inspect(&args.clip).map_err(clip_error)?;
    let origin = setup::FrameOrigin::of_clip(&pre.metadata);
    let calibration = setup::load_calibration(args.calibration.as_deref(), origin)?;
    let fps = nominal_fps(&pre);
    let mut reader = ClipReader::open(&args.clip).map_err(clip_error)?;
    let format = reader.format();
    let mut buf = RawFrameBuf::new(format);
    let spec = EngineSpec {
        calibration,
        mode,
        start,
        time_scale,
        side_by_side: args.side_by_side,
        threads,
        mesopic_compression: args.mesopic_compression,
    };
    let name = args.clip.display().to_string();
    let mut engine =
        Engine::new(spec, format).map_err(|e| CmdError::Usage(format!("{name}: {e}")))?;
    let mut sink = sinks::open(&out, engine.out_width(), engine.out_height(), fps, chroma)?;
    let mut recorder = match &out {
        SinkSpec::Mcap(path) => {
            if path == &args.clip {
                return Err(CmdError::Usage(format!(
                    "--out {}: the same file as the clip",
                    path.display()
                )));
            }
            let mut meta = reader.metadata().clone();
            meta.insert("processed_from".to_string(), name.clone());
            if let Some(v) = origin.metadata_value() {
                meta.insert("sensor".to_string(), v.to_string());
            }
            let size = (engine.out_width(), engine.out_height());
            Some(McapRecorder::create(path, format, Some(size), true, meta)?)
        }
        _ => None,
    };
    let mut progress = Progress::new();
    let total = pre.frames;
    let mut done = 0u64;
    while let Some(info) = reader.next_raw(&mut buf).map_err(clip_error)? {
        let t0 = std::time::Instant::now();
        let frame = engine.process(&buf, &info).map_err(|e| match e {
            CmdError::Usage(m) => CmdError::Usage(format!("{name}: {m}")),
            CmdError::Runtime(m) => CmdError::Runtime(format!("{name}: {m}")),
        })?;
        sink.write(engine.output())?;
        if let Some(rec) = recorder.as_mut() {
            let process_ms = t0.elapsed().as_secs_f64() * 1e3;
            let dropped = mesopic_platform::FrameSource::stats(&reader).dropped;
            rec.raw(&buf, &info)?;
            rec.processed(engine.output(), info.meta.timestamp_ns)?;
            let t = setup::telemetry(&info, &frame, dropped, &[("process", process_ms)]);
            rec.telemetry(&t)?;
        }
        done += 1;
        progress.update(done, total.max(done));
    }
    sink.finish()?;
    if let Some(rec) = recorder.as_mut() {
        rec.finish()?;
    }
    let report = reader.report();
    if let Some(why) = &report.truncated {
        eprintln!(
            "mesopic: warning: {name} is truncated or damaged ({why}); processed the {} whole \
             frames recovered",
            report.frames
        );
    }
    if report.bad_frames > 0 {
        eprintln!(
            "mesopic: warning: {name}: skipped {} undecodable raw frames (first: {})",
            report.bad_frames,
            report.first_bad.as_deref().unwrap_or("?")
        );
    }
    let secs = progress.elapsed_s();
    let throughput = progress.fps(done);
    let last = engine.last().copied();
    let (lc, lr) = last.map_or((f64::NAN, f64::NAN), |r| (r.state.cones, r.state.rods));
    let (gc, gr) = last.map_or((f64::NAN, f64::NAN), |r| (r.goal.cones, r.goal.rods));
    let (num, den) = sinks::frame_rate(fps).unwrap_or((0, 1));
    if args.json {
        let j = serde_json::json!({
            "frames": done,
            "width": engine.out_width(),
            "height": engine.out_height(),
            "frame_rate": format!("{num}/{den}"),
            "dropped": report.dropped,
            "recovered_from_truncation": report.truncated.is_some(),
            "l_cones": lc,
            "l_rods": lr,
            "goal_cones": gc,
            "goal_rods": gr,
            "mode": mode.name(),
            "time_scale": time_scale,
            "seconds": secs,
            "fps": throughput,
            "rebuilds": engine.rebuilds(),
        });
        println!("{j}");
    }
    eprintln!(
        "mesopic: {name}: {done} frames {}x{} at {num}/{den} fps ({} dropped in gaps) -> {} \
         in {secs:.1} s ({throughput:.1} fps); viewer l = ({lc:.3e}, {lr:.3e}), goal ({gc:.3e}, \
         {gr:.3e})",
        engine.out_width(),
        engine.out_height(),
        report.dropped,
        args.out.display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nominal_rate_ignores_gaps() {
        let mut r = recording::ClipReport {
            path: PathBuf::new(),
            frames: 7,
            format: mesopic_platform::FrameFormat {
                width: 4,
                height: 4,
                bit_depth: 12,
                black_level: 0,
                white_level: 4095,
                cfa: Default::default(),
            },
            channels: Default::default(),
            // 10 sequence numbers over 0.9 s, 3 of them missing: still 10 fps.
            sequence_range: Some((0, 9)),
            timestamp_range: Some((0, 900_000_000)),
            dropped: 3,
            gaps: vec![],
            out_of_order: 0,
            exposures_s: vec![],
            gains: vec![],
            bracket_count: 1,
            bad_frames: 0,
            first_bad: None,
            truncated: None,
            metadata: Default::default(),
        };
        assert!((nominal_fps(&r) - 10.0).abs() < 1e-9);
        r.sequence_range = Some((3, 3));
        assert_eq!(nominal_fps(&r), FALLBACK_FPS);
        r.metadata.insert("fps".into(), "25".into());
        assert_eq!(nominal_fps(&r), 25.0);
        // A 60x timelapse: one frame per 6 s of timestamps plays at 10 fps.
        r.sequence_range = Some((0, 10));
        r.timestamp_range = Some((0, 60_000_000_000));
        r.metadata.insert("time_scale".into(), "60".into());
        assert!((nominal_fps(&r) - 10.0).abs() < 1e-9);
    }
}
