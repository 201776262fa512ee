//! Scratch folders for tests that write files: one fresh folder per test, removed when the
//! test passes. The test crates of the workspace include this file by `#[path]` (tools' and
//! platform's unit and integration tests): they cannot depend on this crate, which depends on
//! them.

// Each test binary uses its own subset.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

/// A fresh, empty scratch folder of one test: `mesopic-<name>-<pid>/<n>` under the temp dir,
/// `n` counting the calls of this process (tests of one binary run at once and may share a
/// name). Removed with what it holds when the guard drops, and the process's folder with it
/// once the last is gone; kept when the test fails, to look at. Each `cargo test` left
/// hundreds of megabytes of clips and recordings in the temp dir before.
pub fn scratch_dir(name: &str) -> Scratch {
    static CALLS: AtomicUsize = AtomicUsize::new(0);
    let n = CALLS.fetch_add(1, Ordering::Relaxed);
    let d = std::env::temp_dir()
        .join(format!("mesopic-{name}-{}", std::process::id()))
        .join(n.to_string());
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    Scratch(d)
}

/// A test's scratch folder (see [`scratch_dir`]); derefs to its path.
#[derive(Debug)]
pub struct Scratch(PathBuf);

impl std::ops::Deref for Scratch {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<Path> for Scratch {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        if std::thread::panicking() {
            return;
        }
        let _ = std::fs::remove_dir_all(&self.0);
        // Fails (as meant) while another test's folder is still there.
        if let Some(parent) = self.0.parent() {
            let _ = std::fs::remove_dir(parent);
        }
    }
}
