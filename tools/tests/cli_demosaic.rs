//! `mesopic demosaic` run as a process: a good still round-trips through EXR and TIFF, and
//! every kind of bad input gives exit code 2 and one line naming the problem, never a panic.

mod common;

use common::mesopic as bin;
use std::path::{Path, PathBuf};

fn dir() -> common::Scratch {
    common::scratch_dir("cli-demosaic")
}

/// A 16-bit PNG mosaic: a flat field, P sites at 2000 DN, colour sites at 1000 DN.
fn flat_png(path: &Path, w: u32, h: u32, value_at: impl Fn(u32, u32) -> u16) {
    let img = image::ImageBuffer::<image::Luma<u16>, _>::from_fn(w, h, |x, y| {
        image::Luma([value_at(x, y)])
    });
    img.save(path).unwrap();
}

/// (exit code, stderr) of `mesopic ARGS`.
fn run(args: &[&str]) -> (i32, String) {
    let (code, _, stderr) = common::run(args);
    (code, stderr)
}

#[test]
fn a_flat_still_comes_back_flat_in_exr_and_tiff() {
    let d = dir();
    let raw = d.join("flat.png");
    // SCF1WGWR: P where x + y is even.
    flat_png(
        &raw,
        32,
        16,
        |x, y| if (x + y) % 2 == 0 { 2064 } else { 1064 },
    );
    for ext in ["exr", "tiff"] {
        let out = d.join(format!("flat.{ext}"));
        let (code, err) = run(&[
            "demosaic",
            raw.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--bit-depth",
            "12",
            "--black-level",
            "64",
        ]);
        assert_eq!(code, 0, "{err}");
        let img = image::open(&out).unwrap().into_rgba32f();
        let scale = if ext == "tiff" { 65535.0 } else { 1.0 };
        for p in img.pixels() {
            let v: Vec<f32> = p.0.iter().map(|c| (c * scale).round()).collect();
            // Colour planes hold the colour level, the A channel holds P.
            assert_eq!(v, vec![1000.0, 1000.0, 1000.0, 2000.0], "{ext}");
        }
    }
}

#[test]
fn bad_input_is_exit_code_2_with_a_clear_message() {
    let d = dir();
    let ok = d.join("ok.png");
    flat_png(&ok, 32, 16, |_, _| 100);
    let rgb = d.join("rgb.png");
    image::RgbImage::new(16, 16).save(&rgb).unwrap();
    let hot = d.join("hot.png");
    flat_png(
        &hot,
        32,
        16,
        |x, y| if (x, y) == (5, 3) { 5000 } else { 100 },
    );
    let odd = d.join("odd.png");
    flat_png(&odd, 30, 16, |_, _| 100);
    let truncated = d.join("cut.png");
    let bytes = std::fs::read(&ok).unwrap();
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    let empty = d.join("empty.pgm");
    std::fs::write(&empty, b"").unwrap();
    let zero = d.join("zero.pgm");
    std::fs::write(&zero, b"P5\n0 0\n4095\n").unwrap();
    let out = d.join("out.exr");
    let o = out.to_str().unwrap();
    let p = |p: &PathBuf| p.to_str().unwrap().to_string();
    let cases: Vec<(Vec<String>, &str)> = vec![
        (vec![p(&rgb), "--out".into(), o.into()], "has 3"),
        (
            vec![
                p(&hot),
                "--out".into(),
                o.into(),
                "--bit-depth".into(),
                "12".into(),
            ],
            "above the white level",
        ),
        (
            vec![p(&odd), "--out".into(), o.into()],
            "whole number of 4x4 CFA tiles",
        ),
        (vec![p(&truncated), "--out".into(), o.into()], "corrupt"),
        (vec![p(&empty), "--out".into(), o.into()], "empty"),
        (vec![p(&zero), "--out".into(), o.into()], "empty"),
        (
            vec![p(&d.join("missing.png")), "--out".into(), o.into()],
            "cannot read",
        ),
        (vec![p(&ok), "--out".into(), p(&d.join("out.jpg"))], ".exr"),
        (
            vec![
                p(&ok),
                "--out".into(),
                o.into(),
                "--cfa".into(),
                "PGPGGPGPPGPGGPGP".into(),
            ],
            "no R site",
        ),
        (
            vec![
                p(&ok),
                "--out".into(),
                o.into(),
                "--method".into(),
                "magic".into(),
            ],
            "unknown method",
        ),
        (
            vec![
                p(&ok),
                "--out".into(),
                o.into(),
                "--denoise".into(),
                "median9".into(),
            ],
            "unknown denoise",
        ),
        (
            vec![
                p(&ok),
                "--out".into(),
                o.into(),
                "--black-level".into(),
                "70000".into(),
            ],
            "black-level",
        ),
    ];
    for (args, want) in cases {
        let mut full = vec!["demosaic".to_string()];
        full.extend(args.iter().cloned());
        let refs: Vec<&str> = full.iter().map(|s| s.as_str()).collect();
        let (code, err) = run(&refs);
        assert_eq!(code, 2, "{args:?}: {err}");
        assert!(err.contains(want), "{args:?}: expected {want:?} in {err:?}");
        assert!(
            err.trim().lines().count() <= 3,
            "{args:?}: too chatty: {err}"
        );
    }
}

#[test]
fn help_explains_every_option() {
    let out = bin().args(["demosaic", "--help"]).output().unwrap();
    let help = String::from_utf8_lossy(&out.stdout);
    for opt in [
        "--out",
        "--cfa",
        "--method",
        "--denoise",
        "--bit-depth",
        "--black-level",
        "--white-level",
        "--isa",
        "--threads",
        "SCF1WGWR",
        "median7",
    ] {
        assert!(help.contains(opt), "--help lacks {opt}");
    }
}
