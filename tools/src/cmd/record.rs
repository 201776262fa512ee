//! `mesopic record`: raw frames from a source into an MCAP clip (plus per-frame telemetry), no
//! processing. The same live loop as `mesopic run` ([`crate::live`]): a capture thread, a
//! bounded queue, the clip writer on this thread; frames are dropped and counted if the disk
//! falls behind a live source. SIGINT / SIGTERM stop the capture, every frame captured before
//! the signal is written, and the clip is finished (summary, footer), so it opens everywhere.
//! Without `--frames` or `--duration` it records until the source ends or a signal.

use std::path::Path;
use std::time::Instant;

use clap::Args;
use mesopic_platform::recording::Telemetry;

use super::process::positive;
use super::run::{
    auto_exposure, latency_json, load_config, parse_count, refuse_overwrite, setup_source,
    SourceArgs, SourceSetup, MAX_FRAMES,
};
use crate::error::CmdError;
use crate::live::buttons::{ChipArgs, CHIP_KEYS};
use crate::live::config::Kind;
use crate::live::ring::FrameRing;
use crate::live::strobe::{self, StrobeArgs, StrobeConfig, STROBE_KEYS};
use crate::live::{self, CaptureSettings, Latency, StatusClock};
use crate::sinks::McapRecorder;

/// Keys of `record --config` beyond the source keys.
const RECORD_KEYS: &[(&str, Kind)] = &[
    ("out", Kind::Str),
    ("frames", Kind::Int),
    ("duration", Kind::Num),
    ("telemetry", Kind::Bool),
];

/// Arguments of `mesopic record`.
#[derive(Debug, Clone, Args)]
#[command(
    after_help = "Examples:\n  mesopic record --source sim:balcony --out balcony.mcap \
    --duration 30 --bracket auto\n  \
    mesopic record --source sim:chart --out chart.mcap --frames 20 --bracket 0.001,0.008\n  \
    mesopic record --config rec.toml --out night.mcap   (Ctrl-C stops and finishes the clip)"
)]
pub struct RecordArgs {
    #[command(flatten)]
    pub src: SourceArgs,
    /// The clip to write (.mcap).
    #[arg(long, value_name = "CLIP.mcap")]
    pub out: Option<String>,
    /// Frames to record (default: until the source ends, or Ctrl-C).
    #[arg(
        long,
        value_name = "N",
        conflicts_with = "duration",
        allow_hyphen_values = true
    )]
    pub frames: Option<String>,
    /// Seconds to record, at the source's frame rate.
    #[arg(long, value_name = "S", allow_hyphen_values = true)]
    pub duration: Option<String>,
    /// Leave out the telemetry channel (frames dropped, saturated photosites, write times).
    #[arg(long)]
    pub no_telemetry: bool,
    /// Print a summary (frames captured, written, dropped, latency) as JSON on stdout.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub chip: ChipArgs,
    #[command(flatten)]
    pub strobe: Box<StrobeArgs>,
}

pub fn run(args: &RecordArgs) -> Result<(), CmdError> {
    let keys: Vec<(&str, Kind)> = RECORD_KEYS
        .iter()
        .chain(CHIP_KEYS)
        .chain(STROBE_KEYS)
        .copied()
        .collect();
    let r = load_config(args.src.config.as_deref(), &keys)?;
    let strobe_cfg = StrobeConfig::resolve(&args.chip, &args.strobe, &r)?;
    let out = r.get(args.out.as_deref(), "out", None).ok_or_else(|| {
        CmdError::Usage("record: --out CLIP.mcap is required (or `out` in --config)".into())
    })?;
    // Flags win over the config as a pair: --frames or --duration on the command line
    // replaces whichever of the two the config sets.
    let flags_given = args.frames.is_some() || args.duration.is_some();
    let (frames, duration) = if flags_given {
        (
            r.get(args.frames.as_deref(), "__flag_only", None),
            r.get(args.duration.as_deref(), "__flag_only", None),
        )
    } else {
        (r.get(None, "frames", None), r.get(None, "duration", None))
    };
    if frames.is_some() && duration.is_some() {
        return Err(CmdError::Usage(format!(
            "{}: keys `frames` and `duration` both set; give one",
            args.src
                .config
                .as_deref()
                .map_or("--config".into(), |p| p.display().to_string())
        )));
    }
    let frames = match &frames {
        Some(f) => Some(f.parse(|t| parse_count("--frames", t, MAX_FRAMES))?),
        None => None,
    };
    let duration_s = match &duration {
        Some(d) => Some(d.parse(|t| positive("--duration", t))?),
        None => None,
    };
    let telemetry = !args.no_telemetry
        && r.get(None, "telemetry", None)
            .is_none_or(|s| s.value == "true");
    let SourceSetup {
        opened,
        pacing,
        queue,
        sink_delay,
    } = setup_source(&args.src, &r)?;
    let fps = opened.fps;
    let frames = match (frames, duration_s) {
        (Some(n), _) => n,
        (None, Some(d)) => {
            let n = (d * fps).round();
            if n < 1.0 {
                return Err(CmdError::Usage(format!(
                    "--duration {d}: at {fps} fps that is no frame"
                )));
            }
            (n as u64).min(MAX_FRAMES)
        }
        (None, None) => MAX_FRAMES,
    };
    let label = opened.label.clone();
    let mut metadata = opened.metadata;
    metadata.insert("generator".to_string(), "mesopic record".to_string());
    let mut source = opened.source;
    let format = source.format();
    // The strobe line before the clip: a line that cannot be opened leaves no file.
    let strobe_line = match &strobe_cfg {
        Some(c) => Some(strobe::open(c, 1.0 / fps)?),
        None => None,
    };
    let mut rec = out.parse(|p| {
        refuse_overwrite(opened.file.as_deref(), Path::new(p))?;
        McapRecorder::create(Path::new(p), format, None, telemetry, metadata.clone())
    })?;
    live::signals::install().map_err(CmdError::Runtime)?;
    let ring = FrameRing::new(format, queue + 1, pacing.overflow());
    let settings = CaptureSettings {
        frames,
        pacing,
        auto: auto_exposure(opened.auto_limits, &format),
        strobe: strobe_line,
    };
    eprintln!(
        "mesopic: record {label} {}x{} -> {}{}",
        format.width,
        format.height,
        out.value,
        if frames == MAX_FRAMES {
            " until Ctrl-C".to_string()
        } else {
            format!(", {frames} frames")
        }
    );
    let counters = live::LiveCounters::default();
    let mut latency = Latency::new();
    let mut clock = StatusClock::new();
    let mut written = 0u64;
    let mut allocs = live::AllocMeter::default();
    let (mut min_e, mut max_e) = (f64::INFINITY, 0.0f64);
    let capture = live::run(&mut source, &ring, settings, &counters, |slot| {
        let t0 = Instant::now();
        rec.raw(&slot.buf, &slot.info)?;
        if let Some(d) = sink_delay {
            std::thread::sleep(d);
        }
        let write_ms = t0.elapsed().as_secs_f64() * 1e3;
        if telemetry {
            let white = slot.buf.white_level();
            let saturated = slot.buf.data().iter().filter(|&&v| v >= white).count() as u64;
            let mut t = Telemetry {
                timestamp_ns: slot.info.meta.timestamp_ns,
                sequence: slot.info.meta.sequence,
                // Nothing is processed: no viewer state (null in the JSON).
                l_cones: f64::NAN,
                l_rods: f64::NAN,
                goal_cones: f64::NAN,
                goal_rods: f64::NAN,
                saturated_pixels: saturated,
                dropped: ring.dropped(),
                ..Telemetry::default()
            };
            t.stages[0] = ("write", write_ms);
            t.n_stages = 1;
            rec.telemetry(&t)?;
        }
        latency.add(slot.captured.elapsed());
        written += 1;
        let e = slot.info.meta.exposure_s * slot.info.meta.analogue_gain;
        min_e = min_e.min(e);
        max_e = max_e.max(e);
        allocs.frame(written);
        if let Some((t, fps_now)) = clock.due(written) {
            let (mean, max) = latency.take_window();
            eprintln!(
                "mesopic: {t:.1} s: {written} frames written, {fps_now:.1} fps, latency \
                 {mean:.0} ms (max {max:.0}), dropped {}, exposure {:.3e} s x {:.2}",
                ring.dropped(),
                slot.info.meta.exposure_s,
                slot.info.meta.analogue_gain
            );
        }
        Ok(())
    });
    let finished = rec.finish();
    let capture = capture?;
    let recorded = finished?;
    if let Some(w) = &capture.warning {
        eprintln!("mesopic: warning: {w}");
    }
    let secs = clock.elapsed_s();
    let dropped = ring.dropped();
    if args.json {
        let j = serde_json::json!({
            "source": label,
            "out": out.value,
            "width": format.width,
            "height": format.height,
            "captured": capture.captured,
            "written": recorded,
            "dropped": dropped,
            "source_dropped": capture.source_dropped,
            "skipped": capture.skipped,
            "ended": capture.ended.name(),
            "seconds": secs,
            "latency": latency_json(&latency),
            "bracket_changes": capture.bracket_changes,
            "reconnects": capture.reconnects,
            "exposure_range_s": [min_e, max_e],
            "allocations_per_frame": allocs.per_frame(),
            "strobe": capture.strobe.map(|(pulses, skipped)| {
                serde_json::json!({"pulses": pulses, "skipped": skipped})
            }),
        });
        println!("{j}");
    }
    eprintln!(
        "mesopic: recorded {recorded} of {} frames {}x{} from {label} -> {} in {secs:.1} s, \
         {dropped} dropped behind the writer, {} lost by the source; effective exposures \
         {min_e:.3e}..{max_e:.3e} s, {} bracket changes; stopped by {}",
        capture.captured,
        format.width,
        format.height,
        out.value,
        capture.source_dropped + capture.skipped,
        capture.bracket_changes,
        capture.ended.name()
    );
    Ok(())
}
