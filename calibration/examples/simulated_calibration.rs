//! Prints `data/simulated-rgbp.toml`: the simulated RGBP sensor's calibration (A fitted by
//! Eq. 7, linear response, absolute scale) and its Luther-Ives residual.
//!
//! `cargo run -p mesopic-calibration --example simulated_calibration > calibration/data/simulated-rgbp.toml`
//!
//! With `--curves-csv` it prints the sensor's curves as a spectral CSV instead (the input of
//! `mesopic calibrate spectral --sensor`).

use mesopic_calibration::fit::reference_illuminants;
use mesopic_calibration::{luther_ives_residual, SimulatedSensor, Spectra};

fn main() {
    let sensor = SimulatedSensor::default();
    if std::env::args().any(|a| a == "--curves-csv") {
        print!("{}", sensor.curves_csv());
        return;
    }
    let cal = sensor
        .calibration()
        .expect("the simulated sensor's curves are independent");
    let eye = Spectra::builtin().eye_curves_model_units();
    let report = luther_ives_residual(
        &cal.a,
        &sensor.curves,
        &eye,
        &Spectra::builtin().colorchecker,
        &reference_illuminants(),
    )
    .expect("built-in spectra are valid");
    println!("# The simulated RGBP sensor of calibration/src/sensor.rs, calibrated by");
    println!("# `cargo run -p mesopic-calibration --example simulated_calibration` (do not edit by hand;");
    println!("# a test checks that this file equals the fit). Format: calibration/README.md.");
    println!("#");
    println!("# a: Eq. 7 fit of the sensor curves to the eye in model units (1 nm, 400-700 nm).");
    println!(
        "# scale: e_per_dn / electrons_per_unit, so scale * a * (Z - black) / (t * gain) is LMSR."
    );
    println!(
        "# Luther-Ives residual on the 24 ColorChecker patches under D65, A, 4100 K: median {:.4}, max {:.4} ({}).",
        report.median, report.max, report.worst
    );
    println!();
    print!("{}", cal.to_toml_section());
}
