//! `mesopic still` run as a process.
//!
//! Stills of a spectral ColorChecker (calibration spectra: the 24 reflectances times D65,
//! through the simulated RGBP sensor's curves to raw DN with shot and read noise, mosaiced
//! with the default CFA; calibrated with `calibration/data/simulated-rgbp.toml`):
//! - in daylight (a perfect white at 1000 cd/m^2, viewer adapted to the chart) the full model
//!   renders close to the cones-only rendering (`--mode photopic`): mean CIEDE2000 < 5;
//! - at 0.01 cd/m^2 the patches lose their colour differences (the mean distance of their
//!   u'v' from their mean falls by at least half against the cones-only rendering) and the
//!   neutral patches move toward blue-green (CIELAB b* below the cones-only rendering's).
//!
//! Colour science in test code: sRGB decode -> XYZ (IEC 61966-2-1 primaries, D65) -> CIELAB
//! (D65 white) -> CIEDE2000 (Sharma, Wu & Dalal 2005), and CIE 1976 u'v'.
//!
//! Plus the JSON contract, `--help`, and bad input (exit 2, one line, no panic).

mod common;

use mesopic_calibration::scene::{ChartLayout, Noise, Scene};
use mesopic_calibration::{SimulatedSensor, Spectra};
use std::path::Path;

fn dir() -> common::Scratch {
    common::scratch_dir("cli-still")
}

use common::run;

fn calibration() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../calibration/data/simulated-rgbp.toml")
        .to_str()
        .unwrap()
        .to_string()
}

fn save_png(path: &Path, w: usize, h: usize, data: &[u16]) {
    image::ImageBuffer::<image::Luma<u16>, _>::from_raw(w as u32, h as u32, data.to_vec())
        .unwrap()
        .save(path)
        .unwrap();
}

/// Writes the chart's bracket into `d` under `name` and returns the `--raw` arguments and the scene.
fn chart_bracket(
    d: &Path,
    name: &str,
    white_cd_m2: f64,
    exposures: &[f64],
) -> (Vec<String>, Scene) {
    let scene =
        Scene::colorchecker(&Spectra::builtin().d65, white_cd_m2, ChartLayout::default()).unwrap();
    let sensor = SimulatedSensor::default();
    let mut raws = Vec::new();
    for (k, &t) in exposures.iter().enumerate() {
        let data = scene
            .mosaic(&sensor, t, 1.0, Noise::Seeded(1000 + k as u64))
            .unwrap();
        let p = d.join(format!("{name}-{k}.png"));
        save_png(&p, scene.width, scene.height, &data);
        raws.push(format!("{}@{t}", p.display()));
    }
    (raws, scene)
}

/// Renders the bracket with `extra` options; returns the 8-bit image.
fn render(raws: &[String], out: &Path, extra: &[&str]) -> image::RgbImage {
    let cal = calibration();
    let mut args: Vec<&str> = vec![
        "still",
        "--out",
        out.to_str().unwrap(),
        "--calibration",
        &cal,
    ];
    for r in raws {
        args.push("--raw");
        args.push(r);
    }
    args.extend_from_slice(extra);
    let (code, _, err) = run(&args);
    assert_eq!(code, 0, "{err}");
    image::open(out).unwrap().into_rgb8()
}

fn srgb_decode(v: f64) -> f64 {
    if v <= 0.04045 {
        v / 12.92
    } else {
        ((v + 0.055) / 1.055).powf(2.4)
    }
}

/// Mean linear RGB of the central half of every patch -> XYZ.
fn patch_xyz(img: &image::RgbImage, scene: &Scene) -> Vec<[f64; 3]> {
    scene
        .patches
        .iter()
        .map(|&(x0, y0, w, h)| {
            let mut sum = [0.0f64; 3];
            let mut n = 0.0;
            for y in y0 + h / 4..y0 + 3 * h / 4 {
                for x in x0 + w / 4..x0 + 3 * w / 4 {
                    let p = img.get_pixel(x as u32, y as u32).0;
                    for c in 0..3 {
                        sum[c] += srgb_decode(f64::from(p[c]) / 255.0);
                    }
                    n += 1.0;
                }
            }
            let [r, g, b] = sum.map(|v| v / n);
            // IEC 61966-2-1 linear sRGB -> XYZ (D65).
            [
                0.4124 * r + 0.3576 * g + 0.1805 * b,
                0.2126 * r + 0.7152 * g + 0.0722 * b,
                0.0193 * r + 0.1192 * g + 0.9505 * b,
            ]
        })
        .collect()
}

fn lab([x, y, z]: [f64; 3]) -> [f64; 3] {
    // D65 reference white.
    let (xn, yn, zn) = (0.95047, 1.0, 1.08883);
    let f = |t: f64| {
        let d: f64 = 6.0 / 29.0;
        if t > d * d * d {
            t.cbrt()
        } else {
            t / (3.0 * d * d) + 4.0 / 29.0
        }
    };
    let (fx, fy, fz) = (f(x / xn), f(y / yn), f(z / zn));
    [116.0 * fy - 16.0, 500.0 * (fx - fy), 200.0 * (fy - fz)]
}

/// CIEDE2000 (Sharma, Wu & Dalal 2005), kL = kC = kH = 1.
fn ciede2000(a: [f64; 3], b: [f64; 3]) -> f64 {
    use std::f64::consts::PI;
    let deg = |r: f64| r * 180.0 / PI;
    let rad = |d: f64| d * PI / 180.0;
    let (l1, a1, b1) = (a[0], a[1], a[2]);
    let (l2, a2, b2) = (b[0], b[1], b[2]);
    let c1 = (a1 * a1 + b1 * b1).sqrt();
    let c2 = (a2 * a2 + b2 * b2).sqrt();
    let cm = 0.5 * (c1 + c2);
    let g = 0.5 * (1.0 - (cm.powi(7) / (cm.powi(7) + 25f64.powi(7))).sqrt());
    let (a1p, a2p) = ((1.0 + g) * a1, (1.0 + g) * a2);
    let (c1p, c2p) = ((a1p * a1p + b1 * b1).sqrt(), (a2p * a2p + b2 * b2).sqrt());
    let hp = |b: f64, a: f64| {
        if b == 0.0 && a == 0.0 {
            0.0
        } else {
            let h = deg(b.atan2(a));
            if h < 0.0 {
                h + 360.0
            } else {
                h
            }
        }
    };
    let (h1p, h2p) = (hp(b1, a1p), hp(b2, a2p));
    let dl = l2 - l1;
    let dc = c2p - c1p;
    let dh = if c1p * c2p == 0.0 {
        0.0
    } else if (h2p - h1p).abs() <= 180.0 {
        h2p - h1p
    } else if h2p - h1p > 180.0 {
        h2p - h1p - 360.0
    } else {
        h2p - h1p + 360.0
    };
    let d_h = 2.0 * (c1p * c2p).sqrt() * (rad(dh) / 2.0).sin();
    let lm = 0.5 * (l1 + l2);
    let cmp = 0.5 * (c1p + c2p);
    let hm = if c1p * c2p == 0.0 {
        h1p + h2p
    } else if (h1p - h2p).abs() <= 180.0 {
        0.5 * (h1p + h2p)
    } else if h1p + h2p < 360.0 {
        0.5 * (h1p + h2p + 360.0)
    } else {
        0.5 * (h1p + h2p - 360.0)
    };
    let t = 1.0 - 0.17 * rad(hm - 30.0).cos()
        + 0.24 * rad(2.0 * hm).cos()
        + 0.32 * rad(3.0 * hm + 6.0).cos()
        - 0.20 * rad(4.0 * hm - 63.0).cos();
    let dtheta = 30.0 * (-((hm - 275.0) / 25.0).powi(2)).exp();
    let rc = 2.0 * (cmp.powi(7) / (cmp.powi(7) + 25f64.powi(7))).sqrt();
    let sl = 1.0 + 0.015 * (lm - 50.0).powi(2) / (20.0 + (lm - 50.0).powi(2)).sqrt();
    let sc = 1.0 + 0.045 * cmp;
    let sh = 1.0 + 0.015 * cmp * t;
    let rt = -(rad(2.0 * dtheta)).sin() * rc;
    ((dl / sl).powi(2) + (dc / sc).powi(2) + (d_h / sh).powi(2) + rt * (dc / sc) * (d_h / sh))
        .sqrt()
}

#[test]
fn ciede2000_matches_the_published_test_pairs() {
    // Sharma, Wu & Dalal 2005, Table 1, pairs 1, 7, 17 and 25.
    let pairs = [
        ([50.0, 2.6772, -79.7751], [50.0, 0.0, -82.7485], 2.0425),
        ([50.0, 0.0, 0.0], [50.0, -1.0, 2.0], 2.3669),
        ([50.0, 2.5, 0.0], [73.0, 25.0, -18.0], 27.1492),
        (
            [60.2574, -34.0099, 36.2677],
            [60.4626, -34.1751, 39.4387],
            1.2644,
        ),
    ];
    for (a, b, want) in pairs {
        let got = ciede2000(a, b);
        assert!((got - want).abs() < 1e-4, "{a:?} {b:?}: {got} vs {want}");
    }
}

fn uv([x, y, z]: [f64; 3]) -> [f64; 2] {
    let d = x + 15.0 * y + 3.0 * z;
    [4.0 * x / d, 9.0 * y / d]
}

fn uv_spread(xyz: &[[f64; 3]]) -> f64 {
    let uvs: Vec<[f64; 2]> = xyz.iter().map(|&p| uv(p)).collect();
    let n = uvs.len() as f64;
    let m = [
        uvs.iter().map(|p| p[0]).sum::<f64>() / n,
        uvs.iter().map(|p| p[1]).sum::<f64>() / n,
    ];
    uvs.iter()
        .map(|p| ((p[0] - m[0]).powi(2) + (p[1] - m[1]).powi(2)).sqrt())
        .sum::<f64>()
        / n
}

/// Indices of the neutral patches (white to black).
const NEUTRALS: std::ops::Range<usize> = 18..24;

#[test]
fn daylight_chart_renders_like_its_cones_only_rendering() {
    // A perfect white at 1000 cd/m^2 saturates the P sites in about 0.5 ms: three exposures
    // 2 stops apart cover the white (short) and the black patch (long).
    let d = dir();
    let (raws, scene) = chart_bracket(&d, "day", 1000.0, &[1e-4, 4e-4, 1.6e-3]);
    let full = render(&raws, &d.join("day-full.png"), &[]);
    let cones = render(&raws, &d.join("day-photopic.png"), &["--mode", "photopic"]);
    let (f, c) = (patch_xyz(&full, &scene), patch_xyz(&cones, &scene));
    let des: Vec<f64> = f
        .iter()
        .zip(&c)
        .map(|(a, b)| ciede2000(lab(*a), lab(*b)))
        .collect();
    let mean = des.iter().sum::<f64>() / des.len() as f64;
    println!(
        "daylight chart, full vs photopic: mean CIEDE2000 {mean:.3}, max {:.3}",
        des.iter().fold(0.0f64, |a, &b| a.max(b))
    );
    assert!(mean < 5.0, "mean CIEDE2000 {mean}");
    // The chart is a chart: its patches differ in colour (the test can tell them apart).
    assert!(
        uv_spread(&c) > 0.02,
        "cones-only rendering has no colour: {}",
        uv_spread(&c)
    );
}

#[test]
fn night_chart_loses_colour_and_turns_blue_green() {
    // 0.01 cd/m^2: the same chart needs exposures of seconds (about 370 e-/s in P for white).
    let d = dir();
    let (raws, scene) = chart_bracket(&d, "night", 0.01, &[5.0, 20.0, 80.0]);
    let full = render(&raws, &d.join("night-full.png"), &[]);
    let cones = render(
        &raws,
        &d.join("night-photopic.png"),
        &["--mode", "photopic"],
    );
    let (f, c) = (patch_xyz(&full, &scene), patch_xyz(&cones, &scene));
    let (sf, sc) = (uv_spread(&f), uv_spread(&c));
    println!("night chart: u'v' spread full {sf:.4}, cones only {sc:.4}");
    assert!(sf <= 0.5 * sc, "full {sf} vs cones-only {sc}");
    let b_full: f64 = NEUTRALS.map(|i| lab(f[i])[2]).sum::<f64>() / 6.0;
    let b_cones: f64 = NEUTRALS.map(|i| lab(c[i])[2]).sum::<f64>() / 6.0;
    let a_full: f64 = NEUTRALS.map(|i| lab(f[i])[1]).sum::<f64>() / 6.0;
    println!("night chart neutrals: b* full {b_full:.2} (a* {a_full:.2}), cones only {b_cones:.2}");
    assert!(b_full < b_cones, "b* full {b_full} vs cones-only {b_cones}");
}

#[test]
fn json_reports_the_adapted_state_of_the_scene() {
    let d = dir();
    let (raws, _) = chart_bracket(&d, "json", 100.0, &[1e-3, 4e-3]);
    let cal = calibration();
    let out = d.join("json.png");
    let mut args = vec![
        "still",
        "--out",
        out.to_str().unwrap(),
        "--calibration",
        &cal,
        "--json",
    ];
    for r in &raws {
        args.push("--raw");
        args.push(r);
    }
    let (code, stdout, err) = run(&args);
    assert_eq!(code, 0, "{err}");
    let j: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    for key in [
        "l_cones",
        "l_rods",
        "goal_cones",
        "goal_rods",
        "saturated_pixels",
        "width",
        "height",
    ] {
        assert!(j.get(key).is_some(), "missing {key}: {j}");
    }
    assert_eq!(j["width"], 248);
    assert_eq!(j["height"], 168);
    // Default: adapted to the scene, so the state is the goal. The chart's patches span
    // 3-90 cd/m^2 around an 18 cd/m^2 surround: the goal is near 18 / sqrt(1600) = 0.45.
    let (l, g) = (
        j["l_cones"].as_f64().unwrap(),
        j["goal_cones"].as_f64().unwrap(),
    );
    assert_eq!(l, g);
    assert!((0.1..2.0).contains(&g), "goal {g}");
    assert!((j["kappa_mean"].as_f64().unwrap() - 1.0).abs() < 1e-6);
    // A viewer adapted to daylight sees it darker (kappa < 1) and keeps its own state.
    args.extend_from_slice(&["--adapted-to", "10000"]);
    let (code, stdout, err) = run(&args);
    assert_eq!(code, 0, "{err}");
    let j: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    assert!(
        (j["l_cones"].as_f64().unwrap() - 10000.0 / 40.0).abs() < 1e-6,
        "{j}"
    );
    assert!(j["kappa_mean"].as_f64().unwrap() < 0.5, "{j}");
    // --dump-lmsr writes the calibrated planes: the surround's Y is 18 cd/m^2 within a few %.
    let lmsr = d.join("json-lmsr.exr");
    let mut args2 = args[..args.len() - 2].to_vec();
    args2.extend_from_slice(&["--dump-lmsr", lmsr.to_str().unwrap(), "--dump-rgbp"]);
    let rgbp = d.join("json-rgbp.exr");
    args2.push(rgbp.to_str().unwrap());
    let (code, _, err) = run(&args2);
    assert_eq!(code, 0, "{err}");
    let img = image::open(&lmsr).unwrap().into_rgba32f();
    let p = img.get_pixel(2, 2).0;
    let y = 0.689903 * p[0] + 0.348322 * p[1];
    assert!((y / 18.0 - 1.0).abs() < 0.06, "surround Y {y}");
    assert!(image::open(&rgbp).is_ok());
}

#[test]
fn help_explains_every_option() {
    let (code, stdout, _) = run(&["still", "--help"]);
    assert_eq!(code, 0);
    for opt in [
        "--raw",
        "--out",
        "--calibration",
        "--adapted-to",
        "--state",
        "--mode",
        "--tonemap",
        "--dump-rgbp",
        "--dump-lmsr",
        "--json",
        "--threads",
    ] {
        assert!(stdout.contains(opt), "--help lacks {opt}");
    }
}

#[test]
fn bad_input_is_one_line_and_exit_code_2() {
    let d = dir();
    let a = d.join("bad-a.png");
    let b = d.join("bad-b.png");
    save_png(&a, 16, 16, &[1000; 256]);
    save_png(&b, 32, 16, &[1000; 512]);
    let (a, b) = (
        a.to_str().unwrap().to_string(),
        b.to_str().unwrap().to_string(),
    );
    let out = d.join("bad.png");
    let out = out.to_str().unwrap();
    let cal = calibration();
    let a1 = format!("{a}@0.01");
    let a2 = format!("{a}@0.04");
    let b1 = format!("{b}@0.02");
    let a0 = format!("{a}@0");
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (vec!["--raw", &a1, "--adapted-to", "0"], "--adapted-to"),
        (vec!["--raw", &a1, "--adapted-to", "-5"], "--adapted-to"),
        (vec!["--raw", &a1, "--state", "nan,0.1"], "--state"),
        (vec!["--raw", &a1, "--mode", "mesopic"], "--mode"),
        (vec!["--raw", &a1, "--tonemap", "drago"], "--tonemap"),
        (vec!["--raw", &a1, "--raw", &b1], "same size"),
        (vec!["--raw", &a1, "--raw", &a1], "distinct exposures"),
        (vec!["--raw", &a0], "positive"),
        (vec!["--raw", "/nonexistent/x.png@1"], "cannot read"),
    ];
    for (extra, want) in cases {
        let mut args = vec!["still", "--out", out, "--calibration", &cal];
        args.extend(extra.iter());
        let (code, _, err) = run(&args);
        assert_eq!(code, 2, "{args:?}: {err}");
        assert!(err.contains(want), "{args:?}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "{args:?}: {err}");
    }
    // A good pair for contrast.
    let (code, _, err) = run(&[
        "still",
        "--out",
        out,
        "--calibration",
        &cal,
        "--raw",
        &a1,
        "--raw",
        &a2,
    ]);
    assert_eq!(code, 0, "{err}");
}
