//! Fuzz target: the calibration TOML parser and validator (`Calibration::from_toml_str`) on any
//! text. It must return a calibration or an error naming the origin, never panic; a
//! calibration it accepts writes back to TOML that parses to the same calibration.
#![no_main]

use libfuzzer_sys::fuzz_target;
use mesopic_calibration::Calibration;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    match Calibration::from_toml_str(text, "fuzz.toml") {
        Ok(cal) => {
            let again = Calibration::from_toml_str(&cal.to_toml_string(), "round-trip.toml")
                .expect("a calibration that was accepted writes back to valid TOML");
            // The text form rounds floats to what it prints: compare what it prints.
            assert_eq!(again.to_toml_string(), cal.to_toml_string());
        }
        Err(e) => assert!(e.to_string().contains("fuzz.toml"), "{e}"),
    }
});
