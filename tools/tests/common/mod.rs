//! Shared by the CLI tests: how to start the `mesopic` binary, run it, and where to put files.

// Each test binary uses its own subset of these helpers.
#![allow(dead_code)]

use std::path::Path;
use std::process::Command;

#[path = "../../../tests/src/scratch.rs"]
mod scratch;

/// The `mesopic` binary under test. When the tests themselves run under an emulator (CI runs
/// the aarch64 build under qemu-user, where a child process cannot exec a foreign binary by
/// itself), `MESOPIC_TEST_RUNNER` names the emulator command to prefix, e.g.
/// `qemu-aarch64 -L /usr/aarch64-linux-gnu`.
pub fn mesopic() -> Command {
    let bin = env!("CARGO_BIN_EXE_mesopic");
    match std::env::var("MESOPIC_TEST_RUNNER") {
        Ok(runner) if !runner.trim().is_empty() => {
            let mut parts = runner.split_whitespace();
            let mut cmd = Command::new(parts.next().unwrap());
            cmd.args(parts).arg(bin);
            cmd
        }
        _ => Command::new(bin),
    }
}

/// Runs `mesopic ARGS`: (exit code, stdout, stderr). A panic message is a test failure
/// whatever the exit code: bad input must be a clear error, never a panic.
pub fn run(args: &[&str]) -> (i32, String, String) {
    let out = mesopic().args(args).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(!stderr.contains("panicked"), "{args:?} panicked: {stderr}");
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    (out.status.code().unwrap_or(-1), stdout, stderr)
}

#[allow(unused_imports)] // Each test binary uses its own subset.
pub use scratch::{scratch_dir, Scratch};

/// ffprobe's view of a video's first stream: width, height, frames read, r_frame_rate, and
/// pixel format with colour range (`yuv444p/pc`: full range; older ffmpeg says `yuvj420p` for
/// full-range 4:2:0, normalised here to `yuv420p/pc`).
pub fn ffprobe(path: &Path) -> (u64, u64, u64, String, String) {
    let out = Command::new("ffprobe")
        .args([
            "-v",
            "error",
            "-count_frames",
            "-show_entries",
            "stream=width,height,r_frame_rate,nb_read_frames,pix_fmt,color_range",
            "-of",
            "json",
        ])
        .arg(path)
        .output()
        .unwrap_or_else(|e| {
            panic!(
                "ffprobe could not be started ({e}): this test needs Debian's ffmpeg \
                 (apt-get install -y ffmpeg)"
            )
        });
    assert!(
        out.status.success(),
        "ffprobe failed on {}: {}",
        path.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let st = &v["streams"][0];
    (
        st["width"].as_u64().unwrap(),
        st["height"].as_u64().unwrap(),
        st["nb_read_frames"].as_str().unwrap().parse().unwrap(),
        st["r_frame_rate"].as_str().unwrap().to_string(),
        {
            let pix = st["pix_fmt"].as_str().unwrap();
            let range = st["color_range"].as_str().unwrap_or("unknown");
            match pix.strip_prefix("yuvj") {
                Some(rest) => format!("yuv{rest}/pc"),
                None => format!("{pix}/{range}"),
            }
        },
    )
}
