//! Shared by the CLI tests: how to start the `mesopic` binary, run it, and where to put files.

// Each test binary uses its own subset of these helpers.
#![allow(dead_code)]

use std::path::PathBuf;
use std::process::Command;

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

/// A scratch folder of this test process, `mesopic-<name>-<pid>` under the temp dir.
pub fn scratch_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("mesopic-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}
