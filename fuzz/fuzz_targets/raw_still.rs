//! Fuzz target: the raw still readers of `mesopic still`/`demosaic` (PNG, TIFF, P5 PGM, detected
//! from the first bytes) on any bytes. The reader is the tools' own `io/raw.rs`, compiled in
//! here (the tools crate is a binary). It must return a still or a clear error, never panic;
//! a still it returns is consistent (width x height samples, each within the white level).
#![no_main]

#[allow(dead_code)]
#[path = "../../tools/src/error.rs"]
mod error;

#[allow(dead_code)]
#[path = "../../tools/src/io/raw.rs"]
mod raw;

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(still) = raw::read_raw_bytes("fuzz.raw", data) {
        assert!(still.width > 0 && still.height > 0);
        assert_eq!(still.data.len(), still.width * still.height);
        assert!((1..=16).contains(&still.bit_depth));
        assert!(still.data.iter().all(|&v| v <= still.white_level));
    }
});
