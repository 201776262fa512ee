//! Fuzz target: the MCAP clip reader (`ClipReader::open`, every raw frame into a buffer, the
//! report) on any bytes. It must never panic, hang or allocate without bound: bad files are
//! errors, damaged tails are truncation reports. The bytes go through a file (the reader
//! reads files), one per process, in /dev/shm when there is one.
#![no_main]

use libfuzzer_sys::fuzz_target;
use mesopic_platform::recording::ClipReader;
use mesopic_platform::RawFrameBuf;
use std::path::PathBuf;
use std::sync::OnceLock;

/// Frames read per input at most: a corpus clip has a few; the bound keeps an input that
/// repeats a tiny frame cheap.
const MAX_FRAMES: usize = 256;

fn scratch() -> &'static PathBuf {
    static PATH: OnceLock<PathBuf> = OnceLock::new();
    PATH.get_or_init(|| {
        let dir = if std::path::Path::new("/dev/shm").is_dir() {
            PathBuf::from("/dev/shm")
        } else {
            std::env::temp_dir()
        };
        dir.join(format!("mesopic-fuzz-clip-{}.mcap", std::process::id()))
    })
}

fuzz_target!(|data: &[u8]| {
    let path = scratch();
    std::fs::write(path, data).unwrap();
    let Ok(mut clip) = ClipReader::open(path) else {
        return;
    };
    let format = clip.format();
    // A format the reader accepted is a valid one; a frame buffer of it is allocated once
    // (a huge declared size is bounded by the reader's own checks, not here).
    if format.width.saturating_mul(format.height) > 1 << 24 {
        return;
    }
    let mut buf = RawFrameBuf::new(format);
    for _ in 0..MAX_FRAMES {
        match clip.next_raw(&mut buf) {
            Ok(Some(_)) => {}
            Ok(None) | Err(_) => break,
        }
    }
    let report = clip.report();
    assert!(report.frames as usize <= MAX_FRAMES);
    let _ = report.duration_s();
});
