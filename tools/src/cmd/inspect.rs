//! `mesopic inspect`: what a clip holds (frames, size, duration, brackets, exposure range,
//! drops and gaps, channels), as text or, with `--json`, one JSON object on stdout (the
//! contract of cli.md plus extra keys). A truncated clip is a warning naming how many frames
//! were recovered; a file that is not a clip is exit code 2.

use crate::error::CmdError;
use clap::Args;
use mesopic_platform::recording::{inspect, ClipReport};
use serde_json::json;
use std::path::PathBuf;

/// Arguments of `mesopic inspect`.
#[derive(Debug, Clone, Args)]
#[command(
    after_help = "Examples:\n  mesopic inspect clip.mcap\n  mesopic inspect clip.mcap --json"
)]
pub struct InspectArgs {
    /// The clip (.mcap).
    #[arg(value_name = "CLIP.mcap")]
    pub clip: PathBuf,
    /// Print one JSON object on stdout instead of text.
    #[arg(long)]
    pub json: bool,
}

/// The JSON report (cli.md's keys first, then extras).
pub fn report_json(r: &ClipReport) -> serde_json::Value {
    let f = &r.format;
    json!({
        "frames": r.frames,
        "duration_s": r.duration_s(),
        "width": f.width,
        "height": f.height,
        "channels": r.channels,
        "exposures_s": r.exposures_s,
        "dropped": r.dropped,
        "recovered_from_truncation": r.truncated.is_some(),
        "truncation": r.truncated,
        "gaps": r.gaps.iter().map(|g| json!({"after": g.after, "missing": g.missing})).collect::<Vec<_>>(),
        "out_of_order": r.out_of_order,
        "bad_frames": r.bad_frames,
        "bit_depth": f.bit_depth,
        "black_level": f.black_level,
        "white_level": f.white_level,
        "cfa": f.cfa.to_string(),
        "gains": r.gains,
        "bracket_count": r.bracket_count,
        "first_sequence": r.sequence_range.map(|s| s.0),
        "last_sequence": r.sequence_range.map(|s| s.1),
        "metadata": r.metadata,
    })
}

fn text(r: &ClipReport) -> String {
    let f = &r.format;
    let mut s = format!(
        "{}: {} frames, {}x{}, {}-bit (black {}, white {}), CFA {}, {:.3} s",
        r.path.display(),
        r.frames,
        f.width,
        f.height,
        f.bit_depth,
        f.black_level,
        f.white_level,
        f.cfa,
        r.duration_s()
    );
    if let Some((a, b)) = r.sequence_range {
        s += &format!(" (sequence {a}..{b})");
    }
    s += "\n";
    if let (Some(lo), Some(hi)) = (r.exposures_s.first(), r.exposures_s.last()) {
        s += &format!(
            "exposures: {} distinct, {lo:.4e}..{hi:.4e} s; bracket of up to {}; gains {}..{}\n",
            r.exposures_s.len(),
            r.bracket_count,
            r.gains.first().unwrap_or(&1.0),
            r.gains.last().unwrap_or(&1.0)
        );
    }
    s += "channels:";
    for (topic, n) in &r.channels {
        s += &format!(" {topic} {n},");
    }
    s.pop();
    s += "\n";
    if r.dropped == 0 {
        s += "dropped: 0 (no gaps in the sequence numbers)\n";
    } else {
        s += &format!("dropped: {} in {} gaps:", r.dropped, r.gaps.len());
        for g in r.gaps.iter().take(8) {
            s += &format!(" {} after {},", g.missing, g.after);
        }
        s.pop();
        s += "\n";
    }
    if r.out_of_order > 0 {
        s += &format!("out of order: {} frames\n", r.out_of_order);
    }
    if !r.metadata.is_empty() {
        s += "metadata:";
        for (k, v) in &r.metadata {
            s += &format!(" {k}={v}");
        }
        s += "\n";
    }
    s
}

pub fn run(args: &InspectArgs) -> Result<(), CmdError> {
    let r = inspect(&args.clip).map_err(|e| {
        if e.is_bad_input() {
            CmdError::Usage(e.to_string())
        } else {
            CmdError::Runtime(e.to_string())
        }
    })?;
    if let Some(why) = &r.truncated {
        eprintln!(
            "mesopic: warning: {} is truncated or damaged ({why}); recovered {} whole frames",
            args.clip.display(),
            r.frames
        );
    }
    if r.bad_frames > 0 {
        eprintln!(
            "mesopic: warning: {}: skipped {} undecodable raw frames (first: {})",
            args.clip.display(),
            r.bad_frames,
            r.first_bad.as_deref().unwrap_or("?")
        );
    }
    if args.json {
        println!("{}", report_json(&r));
    } else {
        print!("{}", text(&r));
    }
    Ok(())
}
