//! Shared by the CLI tests: how to start the `mesopic` binary.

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
