//! Fuzz target: the spectral CSV loader (`SpectralTable::from_csv_str`) on any text. It must
//! return a table or an error naming the origin, never panic; an accepted table's curves are
//! finite.
#![no_main]

use libfuzzer_sys::fuzz_target;
use mesopic_calibration::SpectralTable;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    match SpectralTable::from_csv_str(text, "fuzz.csv") {
        Ok(t) => {
            assert_eq!(t.names.len(), t.curves.len());
            for (name, c) in t.names.iter().zip(&t.curves) {
                assert!(c.iter().all(|v| v.is_finite()), "{name}");
            }
        }
        Err(e) => assert!(e.to_string().contains("fuzz.csv"), "{e}"),
    }
});
