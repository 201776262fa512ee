//! Disk full during `mesopic run --record` (issue 8): the recording stops with a clear error,
//! the clip stays valid up to its last complete chunk, and the display goes on to the last
//! frame. The "disk" is a file-size limit (`ulimit -f` in the shell that starts the binary):
//! the clip grows past it, the display's PNG frames (each far smaller) do not.

mod common;

use std::process::Command;

use common::{run, scratch_dir};

/// Frames of the run: 100 raw frames of 64x48 are about 600 KiB of clip.
const FRAMES: usize = 100;

/// The limit, KiB (`ulimit -f` counts 1024-byte blocks): a few 10-frame chunks fit, the
/// whole clip does not; one 64x48 PNG is a few KiB.
const LIMIT_KIB: u32 = 200;

#[test]
fn a_full_disk_stops_the_recording_not_the_display_and_the_clip_stays_valid() {
    let d = scratch_dir("disk-full");
    let clip = d.join("rec.mcap");
    let frames = d.join("frames");
    // The binary, behind the emulator when the tests run under one (see common::mesopic).
    let runner = std::env::var("MESOPIC_TEST_RUNNER").unwrap_or_default();
    let script = format!(
        "ulimit -f {LIMIT_KIB}; exec {runner} {bin} run --source sim:chart --size 64x48 \
         --pace fast --frames {FRAMES} --display png:{png} --record {clip}",
        bin = env!("CARGO_BIN_EXE_mesopic"),
        png = frames.display(),
        clip = clip.display(),
    );
    let out = Command::new("sh").args(["-c", &script]).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("panicked"), "{err}");
    // A runtime failure (exit 1), said clearly, after the whole run was displayed.
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("recording stopped"), "{err}");
    assert!(err.to_lowercase().contains("disk full"), "{err}");
    let shown = std::fs::read_dir(&frames).unwrap().count();
    assert_eq!(
        shown, FRAMES,
        "the display wrote {shown} of {FRAMES} frames"
    );
    // The clip opens cleanly (no truncation to recover from) with the frames that fit.
    let (code, stdout, err) = run(&["inspect", clip.to_str().unwrap(), "--json"]);
    assert_eq!(code, 0, "{err}");
    let j: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    let n = j["frames"].as_u64().unwrap();
    assert!(n >= 10 && n < FRAMES as u64, "{n} frames recorded: {j}");
    assert_eq!(j["recovered_from_truncation"], false, "{j}");
    let size = std::fs::metadata(&clip).unwrap().len();
    assert!(size <= u64::from(LIMIT_KIB) * 1024, "{size} bytes");
}
