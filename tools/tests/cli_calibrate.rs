//! `mesopic calibrate spectral` run as a process: the Luther-Ives residual it prints (text on
//! stderr, `--json` on stdout) is the library's figure, and its D65 median is the one the
//! end-to-end chart test (`tests/tests/spectral_chart.rs`) measures through the pipeline: the
//! shipped calibration of the simulated sensor against its exact curves, under D65.
//!
//! Plus bad input: a sensor CSV with a non-numeric cell is exit 2 with one clear line.

mod common;

use common::{run, scratch_dir};
use mesopic_calibration::fit::{luther_ives_residual, reference_illuminants};
use mesopic_calibration::format::SIMULATED_RGBP_TOML;
use mesopic_calibration::{
    fit_rgbp_to_lmsr, Calibration, PartialCalibration, SimulatedSensor, Spectra, SpectralTable,
};

/// How close the tool's D65 median must be to the shipped calibration's (fractions). Why 1e-6:
/// the tool fits A from the CSV, whose curves carry 10 significant digits; that moves a
/// residual of a few percent by far less than this, while any other difference (another
/// illuminant, patch set or error measure) moves it by 1e-3 or more.
const SHIPPED_TOL: f64 = 1e-6;

/// Writes the simulated sensor's curves and returns the CSV's path.
fn sensor_csv(dir: &std::path::Path) -> String {
    let p = dir.join("sensor.csv");
    std::fs::write(&p, SimulatedSensor::default().curves_csv()).unwrap();
    p.to_str().unwrap().to_string()
}

#[test]
fn spectral_prints_the_library_residual_and_the_d65_median_of_the_chart_test() {
    let d = scratch_dir("cli-calibrate");
    let csv = sensor_csv(&d);
    let out = d.join("fitted.toml");
    let (code, stdout, stderr) = run(&[
        "calibrate",
        "spectral",
        "--sensor",
        &csv,
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(code, 0, "{stderr}");
    let j: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();

    // The library on the same CSV: the same A and the same report.
    let spectra = Spectra::builtin();
    let eye = spectra.eye_curves_model_units();
    let curves = SpectralTable::load(&csv)
        .unwrap()
        .columns(["R", "G", "B", "P"], &csv)
        .unwrap();
    let a = fit_rgbp_to_lmsr(&curves, &eye).unwrap();
    let lib = luther_ives_residual(
        &a,
        &curves,
        &eye,
        &spectra.colorchecker,
        &reference_illuminants(),
    )
    .unwrap();
    let f = |v: &serde_json::Value| v.as_f64().unwrap();
    assert!((f(&j["median"]) - lib.median).abs() <= 1e-12 * lib.median);
    assert!((f(&j["max"]) - lib.max).abs() <= 1e-12 * lib.max);
    assert_eq!(j["worst"], lib.worst.as_str());
    let by = lib.by_illuminant();
    let ills = j["illuminants"].as_array().unwrap();
    assert_eq!(ills.len(), 3);
    assert_eq!(j["patches"].as_array().unwrap().len(), 3 * 24);
    for (got, want) in ills.iter().zip(&by) {
        assert_eq!(got["name"], want.illuminant.as_str());
        assert!((f(&got["median"]) - want.median).abs() <= 1e-12 * want.median);
        // The text line carries the same figures, rounded to 0.01%.
        let text = format!(
            "{} median {:.2}%, max {:.2}%",
            want.illuminant,
            100.0 * want.median,
            100.0 * want.max
        );
        assert!(stderr.contains(&text), "{text:?} not in {stderr}");
    }
    assert!(stderr.contains(&format!("median {:.2}%", 100.0 * lib.median)));

    // The D65 median is the chart test's figure: the shipped A on the exact curves.
    let shipped = Calibration::from_toml_str(SIMULATED_RGBP_TOML, "simulated-rgbp.toml").unwrap();
    let sensor = SimulatedSensor::default();
    let chart = luther_ives_residual(
        &shipped.sensor.a,
        &sensor.curves,
        &eye,
        &spectra.colorchecker,
        &[("D65".to_string(), spectra.d65)],
    )
    .unwrap();
    let d65 = ills.iter().find(|i| i["name"] == "D65").unwrap();
    assert!(
        (f(&d65["median"]) - chart.median).abs() <= SHIPPED_TOL,
        "tool {} vs chart test {}",
        f(&d65["median"]),
        chart.median
    );
    // The residual under D65 alone is not the all-illuminant one (A is harder).
    assert!((chart.median - lib.median).abs() > 1e-4);

    // The written section loads, with the fitted A.
    let written = PartialCalibration::load(&out).unwrap().complete();
    for (row, want) in written.sensor.a.iter().zip(&a) {
        for (x, y) in row.iter().zip(want) {
            assert!((x - y).abs() <= 1e-9 * y.abs().max(1.0), "{x} {y}");
        }
    }
}

#[test]
fn spectral_rejects_a_csv_with_a_non_numeric_cell() {
    let d = scratch_dir("cli-calibrate-bad");
    let text = SimulatedSensor::default()
        .curves_csv()
        .replacen("\n450,", "\n450,oops", 1);
    let p = d.join("bad.csv");
    std::fs::write(&p, text).unwrap();
    let out = d.join("never.toml");
    let (code, _, stderr) = run(&[
        "calibrate",
        "spectral",
        "--sensor",
        p.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(code, 2, "{stderr}");
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
    assert!(stderr.contains("bad.csv"), "{stderr}");
    assert!(!out.exists());
}
