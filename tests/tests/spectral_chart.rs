//! The spectral ColorChecker through the real pipeline (issue 3, item 5): the 24 Ohta
//! reflectances under D65 (a perfect white at [`WHITE_CD_M2`]) on the 18% grey surround, rendered
//! through the simulated RGBP sensor's curves and noise model into raw 12-bit mosaics (default
//! CFA, black level 64) for a bracket of three exposures, then demosaicked, merged and taken to
//! LMSR by [`Pipeline`] with the sensor's shipped calibration (`simulated-rgbp.toml`).
//!
//! Each patch's mean LMSR over its central [`INNER`] x [`INNER`] pixels (8 px away from every
//! patch edge, beyond the demosaicer's reach) is compared with
//! - the spectral truth `r_e (rho E)` (eye curves in model units): the relative error
//!   `|LMSR - truth| / |truth|` (Euclidean over L, M, S, R), median over the 24 patches, must
//!   be at most 3%;
//! - the prediction of the calibration itself, `scale * A * b_s` with `b_s` the sensor's
//!   electrons per second (what a perfect demosaic and merge would give): within
//!   [`PIPELINE_TOL`] on every patch. That error is the pipeline's own (demosaic bias, merge,
//!   rounding, noise); the first is the calibration's (the Luther-Ives residual of A).
//!
//! So the measured median must equal the Luther-Ives residual of the shipped A under D65 (what
//! `mesopic calibrate spectral` prints as "D65 median") up to the pipeline's own error: within
//! [`MEDIAN_AGREEMENT`]. Run with `--nocapture` to see every patch.
//!
//! Measured (2026-12-12): median 2.48% against the truth, 2.43% Luther-Ives under D65; the
//! pipeline's own error at most 0.9% per patch with noise and under 0.2% without. The largest
//! own error is the white patch's P, 1.4% low: in the long exposure P is clipped, and with
//! noise the demosaicer interpolates 69% of its P values at 3957..4030 DN instead of the clipped
//! 4031 (the ratio restore scales the clipped value by noisy colour ratios), so the merge takes
//! them as valid samples with a small hat weight. Without the clipped exposure the error is
//! 0.01%. The fix belongs in the demosaicer (an output interpolated from a clipped photosite
//! should stay at the clip level) or in a merge that ignores DN within a few % of saturation.

use mesopic_calibration::fit::{luther_ives_residual, LutherIvesReport};
use mesopic_calibration::format::{Response as CalResponse, SIMULATED_RGBP_TOML};
use mesopic_calibration::scene::{ChartLayout, Noise, Scene};
use mesopic_calibration::{Calibration, SimulatedSensor, Spectra};
use mesopic_pipeline::color::{ColorTransform, Mat4, PhotopicWeights};
use mesopic_pipeline::pipeline::{Pipeline, PipelineSettings, SensorParams};
use mesopic_pipeline::radiance::Response;
use mesopic_pipeline::render::DisplayParams;
use mesopic_pipeline::{FrameMeta, MosaicView};

/// Luminance of a perfect white reflector, cd/m^2: an indoor chart under a bright lamp, well in
/// the photopic range so that the comparison is about colour, not about noise.
const WHITE_CD_M2: f64 = 1000.0;
/// The chart's geometry: 64-px patches (twice the default) so that each patch mean averages
/// enough photosites of the sparse R and B sites (A mixes channels with coefficients of a few
/// hundred and opposite signs, so it amplifies their shot noise).
const LAYOUT: ChartLayout = ChartLayout { patch: 64, gap: 8 };
/// Side of the measured square at each patch's centre, pixels: the patch less 8 px on every
/// side (the demosaicer's tents and impulse filter reach at most 3 px).
const INNER: usize = 48;
/// The bound on the median relative LMSR error against the spectral truth.
const TRUTH_MEDIAN_TOL: f64 = 0.03;
/// Largest relative error of a noisy patch against the calibration's own prediction. Why 1%:
/// shot noise of the sparse R and B sites, amplified by A, leaves about 0.3% on a 48 x 48 mean
/// (0.5-1% on the default chart's 16 x 16 centres), and the pipeline's own bias (next) is
/// far below; 1% is a third of the whole 3% budget.
const PIPELINE_TOL: f64 = 0.01;
/// Largest relative error of a noise-free patch against the prediction: what demosaic, merge,
/// f32 arithmetic and rounding to DN leave on a flat area. Why 0.2%: rounding to whole DN is
/// below 0.05% of any channel of these patches at the bracket's middle exposure, amplified by
/// A a few times.
const BIAS_TOL: f64 = 0.002;
/// How close the measured median must come to the Luther-Ives median under D65 (absolute, as a
/// fraction): the pipeline's own error, [`PIPELINE_TOL`] at most per patch, moves a median of
/// relative errors by at most about that much.
const MEDIAN_AGREEMENT: f64 = 0.005;
/// Seed of the sensor noise of the first exposure (the others follow): any fixed number.
const NOISE_SEED: u64 = 3_000;

/// The shipped calibration of the simulated sensor, as the tools load it.
fn calibration() -> Calibration {
    Calibration::from_toml_str(SIMULATED_RGBP_TOML, "simulated-rgbp.toml").unwrap()
}

/// The pipeline's sensor numbers from the calibration (as `tools/src/setup.rs` builds them).
fn sensor_params(cal: &Calibration) -> SensorParams {
    let s = &cal.sensor;
    assert!(matches!(s.response, CalResponse::Linear));
    SensorParams {
        response: Response::linear(s.white_level - s.black_level).unwrap(),
        color: ColorTransform {
            a: Mat4(s.a.map(|row| row.map(|v| v as f32))),
            scale: s.scale as f32,
            photopic: PhotopicWeights::default(),
            threads: 1,
        },
    }
}

/// `|a - b| / |b|` over four channels.
fn relative_error(a: &[f64; 4], b: &[f64; 4]) -> f64 {
    let norm = |v: [f64; 4]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
    norm(std::array::from_fn(|c| a[c] - b[c])) / norm(*b)
}

fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let n = s.len();
    if n % 2 == 1 {
        s[n / 2]
    } else {
        0.5 * (s[n / 2 - 1] + s[n / 2])
    }
}

/// What the test measured, patch by patch.
struct Measured {
    scene: Scene,
    /// Mean LMSR of each patch's centre, from the pipeline.
    lmsr: Vec<[f64; 4]>,
    /// `scale * A * b_s` of each patch (no demosaic, no merge, no noise).
    predicted: Vec<[f64; 4]>,
}

/// Runs the chart through the pipeline with a bracket around the exposure that puts the white
/// patch's brightest channel at 80% of full scale.
fn measure(noise: bool) -> Measured {
    let spectra = Spectra::builtin();
    let scene = Scene::colorchecker(&spectra.d65, WHITE_CD_M2, LAYOUT).unwrap();
    let sensor = SimulatedSensor::default();
    let cal = calibration();
    let params = sensor_params(&cal);
    let white_rate = sensor
        .electron_rates(&scene.surfaces[18].1)
        .iter()
        .fold(0.0f64, |m, &r| m.max(r));
    let t_mid = 0.8 * sensor.full_well_e / white_rate;
    // One stop and a half each way: the long exposure clips the light patches, the short one
    // keeps the surround and white well inside the range, and the dark patches get most of
    // their weight from the long one.
    let exposures = [t_mid / 3.0, t_mid, 3.0 * t_mid];
    let (w, h) = (scene.width, scene.height);
    let settings = PipelineSettings {
        exposures: exposures.len(),
        ..PipelineSettings::default()
    };
    let mut p =
        Pipeline::new(w, h, sensor.cfa, params, DisplayParams::default(), settings).unwrap();
    let mut out = vec![0u8; 3 * w * h];
    for (k, &t) in exposures.iter().enumerate() {
        let noise = if noise {
            Noise::Seeded(NOISE_SEED + k as u64)
        } else {
            Noise::None
        };
        let raw = scene.mosaic(&sensor, t, 1.0, noise).unwrap();
        let view = MosaicView::new(
            &raw,
            w,
            h,
            w,
            sensor.bit_depth as u8,
            sensor.black_level,
            sensor.white_level,
        )
        .unwrap();
        let meta = FrameMeta {
            sequence: k as u64,
            timestamp_ns: 0,
            exposure_s: t,
            analogue_gain: 1.0,
        };
        p.push_exposure(&view, &meta).unwrap();
    }
    let report = p.render(&mut out).unwrap();
    assert_eq!(report.exposures, 3);
    assert_eq!(
        report.saturated_pixels, 0,
        "no pixel is clipped in every exposure"
    );
    let s = &cal.sensor;
    let mut lmsr = Vec::new();
    let mut predicted = Vec::new();
    for (k, &(x0, y0, pw, ph)) in scene.patches.iter().enumerate() {
        let (cx, cy) = (x0 + (pw - INNER) / 2, y0 + (ph - INNER) / 2);
        let mut sum = [0.0f64; 4];
        for y in cy..cy + INNER {
            for x in cx..cx + INNER {
                for (c, v) in sum.iter_mut().enumerate() {
                    *v += f64::from(p.lmsr().planes[c].data()[y * w + x]);
                }
                assert_eq!(p.mask().data()[y * w + x], 0, "patch {k} flagged saturated");
            }
        }
        lmsr.push(sum.map(|v| v / (INNER * INNER) as f64));
        // DN per second at unit gain = electrons per second / e_per_dn (dark current included:
        // the pipeline does not remove it either).
        let b = sensor
            .electron_rates(&scene.surfaces[k].1)
            .map(|r| (r + sensor.dark_current_e_per_s) / sensor.e_per_dn);
        predicted.push(std::array::from_fn(|e| {
            s.scale * (0..4).map(|j| s.a[e][j] * b[j]).sum::<f64>()
        }));
    }
    Measured {
        scene,
        lmsr,
        predicted,
    }
}

/// The Luther-Ives residual of the shipped A on the chart under D65 alone.
fn luther_ives_d65() -> LutherIvesReport {
    let spectra = Spectra::builtin();
    let sensor = SimulatedSensor::default();
    luther_ives_residual(
        &calibration().sensor.a,
        &sensor.curves,
        &spectra.eye_curves_model_units(),
        &spectra.colorchecker,
        &[("D65".to_string(), spectra.d65)],
    )
    .unwrap()
}

#[test]
fn colorchecker_lmsr_is_within_3_percent_of_the_spectral_truth() {
    let m = measure(true);
    let li = luther_ives_d65();
    let mut to_truth = Vec::new();
    println!("patch                 err vs truth  vs A prediction  Luther-Ives (D65)");
    for k in 0..m.lmsr.len() {
        let truth = m.scene.truth_lmsr(k);
        let e_truth = relative_error(&m.lmsr[k], &truth);
        let e_pred = relative_error(&m.lmsr[k], &m.predicted[k]);
        println!(
            "{:20}  {:11.3}%  {:14.3}%  {:16.3}%",
            m.scene.surfaces[k].0,
            100.0 * e_truth,
            100.0 * e_pred,
            100.0 * li.patches[k].relative_error
        );
        assert!(
            e_pred <= PIPELINE_TOL,
            "patch {k} ({}): the pipeline is {:.3}% from the calibration's own prediction",
            m.scene.surfaces[k].0,
            100.0 * e_pred
        );
        to_truth.push(e_truth);
    }
    let med = median(&to_truth);
    println!(
        "median: {:.3}% vs truth; Luther-Ives median under D65 {:.3}%",
        100.0 * med,
        100.0 * li.median
    );
    assert!(
        med <= TRUTH_MEDIAN_TOL,
        "median LMSR error {:.3}% > 3%",
        100.0 * med
    );
    assert!(
        (med - li.median).abs() <= MEDIAN_AGREEMENT,
        "measured median {:.3}% but the Luther-Ives residual under D65 is {:.3}%",
        100.0 * med,
        100.0 * li.median
    );
}

#[test]
fn the_prediction_is_the_spectral_fit_so_the_two_errors_separate() {
    // The calibration's prediction differs from the truth exactly by the Luther-Ives residual
    // of each patch (up to the dark current, 10 e/s against millions): this pins the
    // comparison above to the same figure `mesopic calibrate spectral` prints.
    let m = measure(false);
    let li = luther_ives_d65();
    for k in 0..m.predicted.len() {
        let e = relative_error(&m.predicted[k], &m.scene.truth_lmsr(k));
        assert!(
            (e - li.patches[k].relative_error).abs() < 1e-4,
            "patch {k}: {e} vs {}",
            li.patches[k].relative_error
        );
    }
}

#[test]
fn without_noise_the_pipeline_adds_almost_nothing_to_the_fit() {
    // Noise-free mosaics: what is left between the pipeline and the calibration's prediction
    // is the bias of demosaic and merge on flat patches.
    let m = measure(false);
    for k in 0..m.lmsr.len() {
        let e = relative_error(&m.lmsr[k], &m.predicted[k]);
        assert!(
            e <= BIAS_TOL,
            "patch {k} ({}): {:.4}% from the prediction without noise",
            m.scene.surfaces[k].0,
            100.0 * e
        );
    }
}
