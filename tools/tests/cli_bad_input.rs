//! Bad input everywhere, against the real binary: a table of bad raw stills, calibration TOML,
//! spectral CSV, MCAP clips and command-line values. Every row must exit with code 2 (bad
//! input), say on stderr what is wrong (the file and the field or key, each row lists the
//! words it needs), stay short, and never panic (`common::run` fails on "panicked"). A row
//! that hangs fails the test by its timeout.

mod common;

use mesopic_pipeline::{CfaTile, FrameMeta};
use mesopic_platform::recording::{ClipWriter, RecordingOptions};
use mesopic_platform::{FrameFormat, FrameInfo, RawFrameBuf};
use std::path::Path;
use std::time::{Duration, Instant};

/// A row must finish within this (the slowest bad input is a small clip or PNG; a hang is a
/// bug).
const ROW_TIMEOUT: Duration = Duration::from_secs(60);

fn s(p: &Path) -> String {
    p.to_str().unwrap().to_string()
}

fn png16(path: &Path, w: u32, h: u32, v: u16) {
    image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_pixel(w, h, image::Luma([v]))
        .save(path)
        .unwrap();
}

/// A tiny valid clip (16x16, 3 frames) and its bytes.
fn clip(path: &Path) -> Vec<u8> {
    let f = FrameFormat {
        width: 16,
        height: 16,
        bit_depth: 12,
        black_level: 64,
        white_level: 4095,
        cfa: CfaTile::default(),
    };
    let mut w = ClipWriter::create(path, f, &RecordingOptions::default()).unwrap();
    let mut b = RawFrameBuf::new(f);
    b.data_mut().fill(1000);
    for seq in 0..3 {
        let info = FrameInfo {
            meta: FrameMeta {
                sequence: seq,
                timestamp_ns: seq * 40_000_000,
                exposure_s: 0.01,
                analogue_gain: 1.0,
            },
            bracket_index: 0,
            bracket_count: 1,
        };
        w.write_raw(&b, &info).unwrap();
    }
    w.finish().unwrap();
    std::fs::read(path).unwrap()
}

/// An MCAP file, written byte by byte after the spec, whose only channel is not
/// `/mesopic/raw`: header, one channel, one message, data end, footer, magic.
fn mcap_without_raw(path: &Path) {
    const MAGIC: &[u8] = b"\x89MCAP0\r\n";
    fn record(out: &mut Vec<u8>, op: u8, body: &[u8]) {
        out.push(op);
        out.extend_from_slice(&(body.len() as u64).to_le_bytes());
        out.extend_from_slice(body);
    }
    fn string(body: &mut Vec<u8>, s: &str) {
        body.extend_from_slice(&(s.len() as u32).to_le_bytes());
        body.extend_from_slice(s.as_bytes());
    }
    let mut out = MAGIC.to_vec();
    let mut header = Vec::new();
    string(&mut header, "");
    string(&mut header, "hand-made");
    record(&mut out, 0x01, &header);
    let mut channel = vec![1, 0, 0, 0]; // id 1, no schema
    string(&mut channel, "/camera/other");
    string(&mut channel, "json");
    channel.extend_from_slice(&0u32.to_le_bytes()); // no metadata
    record(&mut out, 0x04, &channel);
    let mut message = vec![1, 0];
    message.extend_from_slice(&1u32.to_le_bytes());
    message.extend_from_slice(&1u64.to_le_bytes());
    message.extend_from_slice(&1u64.to_le_bytes());
    message.extend_from_slice(b"{}");
    record(&mut out, 0x05, &message);
    record(&mut out, 0x0F, &[0; 4]);
    record(&mut out, 0x02, &[0; 20]);
    out.extend_from_slice(MAGIC);
    std::fs::write(path, out).unwrap();
}

const GOOD_A: &str =
    "a = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]";

/// A spectral CSV for a sensor (R,G,B,P) over `from..=to` nm in 10 nm steps, with `cell` at
/// the second row's G.
fn sensor_csv(header: &str, from: u32, to: u32, cell: &str) -> String {
    let mut t = format!("{header}\n");
    for (i, nm) in (from..=to).step_by(10).enumerate() {
        let g = if i == 1 {
            cell.to_string()
        } else {
            "0.5".into()
        };
        t += &format!("{nm},0.1,{g},0.3,0.9\n");
    }
    t
}

struct Row {
    args: Vec<String>,
    /// Words stderr must contain (the file, the field, the problem).
    want: Vec<String>,
}

#[test]
fn every_bad_input_is_exit_code_2_naming_the_file_and_field() {
    let d = common::scratch_dir("bad-input");
    let w = |name: &str, bytes: &[u8]| -> String {
        let p = d.join(name);
        std::fs::write(&p, bytes).unwrap();
        s(&p)
    };
    let out_exr = s(&d.join("out.exr"));
    let out_png = s(&d.join("out.png"));
    let out_toml = s(&d.join("out.toml"));
    let out_dir = s(&d.join("frames/"));

    // Raw stills.
    let good = d.join("good.png");
    png16(&good, 32, 16, 1000);
    let good = s(&good);
    let good_bytes = std::fs::read(&good).unwrap();
    let cut_png = w("cut.png", &good_bytes[..good_bytes.len() / 2]);
    let rgb_tiff = d.join("rgb.tiff");
    image::ImageBuffer::<image::Rgb<u16>, Vec<u16>>::new(8, 8)
        .save(&rgb_tiff)
        .unwrap();
    let rgb_tiff = s(&rgb_tiff);
    let rgba_png = d.join("rgba.png");
    image::RgbaImage::new(8, 8).save(&rgba_png).unwrap();
    let rgba_png = s(&rgba_png);
    let pgm_header = w("header.pgm", b"P5\n32 sixteen\n4095\n");
    let pgm_maxval0 = w("maxval0.pgm", b"P5\n32 16\n0\n\x00\x00");
    let pgm_maxval_big = w(
        "maxval70000.pgm",
        b"P5\n2 2\n70000\n\x00\x00\x00\x00\x00\x00\x00\x00",
    );
    let pgm_short = w("short.pgm", b"P5\n32 16\n4095\n\x00\x01\x02\x03");
    // A sample above the maxval (found by the raw_still fuzz target).
    let header = b"P5\n4 4\n100\n";
    let mut over = header.to_vec();
    over.extend_from_slice(&[50; 16]);
    // Sample 5 of a 4-wide image: x 1, y 1.
    over[header.len() + 5] = 200;
    let pgm_over = w("over.pgm", &over);
    let pgm_ascii = w("ascii.pgm", b"P2\n2 2\n255\n1 2 3 4\n");
    let pgm_huge = w("huge.pgm", b"P5\n4294967295 4294967295\n65535\n\x00\x00");
    let text_raw = w("notes.png", b"this is not an image at all");
    let empty_raw = w("empty.pgm", b"");
    let hot = d.join("hot12.png");
    png16(&hot, 32, 16, 5000);
    let hot = s(&hot);

    // Calibration TOML.
    let cal = |name: &str, body: &str| w(name, body.as_bytes());
    let unknown_key = cal(
        "unknown.toml",
        &format!("[sensor]\n{GOOD_A}\nbit_dept = 12\n"),
    );
    let a_3x4 = cal(
        "a3x4.toml",
        "[sensor]\na = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]]\n",
    );
    let a_nan = cal(
        "anan.toml",
        "[sensor]\na = [[nan, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]\n",
    );
    let lut = cal(
        "lut.toml",
        &format!(
            "[sensor]\n{GOOD_A}\n[sensor.response]\ncodes = [0, 64, 128, 4095]\n\
             r = [0.0, 10.0, 5.0, 4031.0]\ng = [0.0, 1.0, 2.0, 3.0]\nb = [0.0, 1.0, 2.0, 3.0]\n\
             p = [0.0, 1.0, 2.0, 3.0]\n"
        ),
    );
    let no_a = cal("noa.toml", "[sensor]\nbit_depth = 12\n");
    let no_m = cal("nom.toml", "[display]\ntransfer = \"srgb\"\n");
    let not_toml = cal("syntax.toml", "[sensor\na = 1\n");
    let scale0 = cal("scale0.toml", &format!("[sensor]\n{GOOD_A}\nscale = 0.0\n"));
    let unknown_section = cal("section.toml", &format!("[sensors]\n{GOOD_A}\n"));

    // Spectral CSV.
    let csv = |name: &str, body: &str| w(name, body.as_bytes());
    let short_range = csv(
        "range.csv",
        &sensor_csv("wavelength_nm,R,G,B,P", 450, 700, "0.5"),
    );
    let non_numeric = csv(
        "cell.csv",
        &sensor_csv("wavelength_nm,R,G,B,P", 400, 700, "lots"),
    );
    let bad_header = csv("header.csv", &sensor_csv("nm,R,G,B,P", 400, 700, "0.5"));
    let missing_p = csv("nop.csv", "wavelength_nm,R,G,B\n400,1,1,1\n700,1,1,1\n");
    let nan_cell = csv(
        "nan.csv",
        &sensor_csv("wavelength_nm,R,G,B,P", 400, 700, "NaN"),
    );
    let empty_csv = csv("empty.csv", "");

    // Clips.
    let good_clip = d.join("good.mcap");
    let clip_bytes = clip(&good_clip);
    let not_mcap = w(
        "text.mcap",
        b"just some text, long enough to read as a header",
    );
    let empty_mcap = w("empty.mcap", b"");
    let no_raw = d.join("noraw.mcap");
    mcap_without_raw(&no_raw);
    let no_raw = s(&no_raw);
    // Cut inside the header: nothing recoverable.
    let cut_mcap = w("cut.mcap", &clip_bytes[..20]);
    let magic_only = w("magic.mcap", &clip_bytes[..8]);

    let ok_raw = format!("{good}@0.01");
    let still = |extra: &[&str]| -> Vec<String> {
        let mut a = vec!["still", "--out", &out_png];
        a.extend_from_slice(extra);
        a.iter().map(|x| x.to_string()).collect()
    };
    let demosaic = |raw: &str, extra: &[&str]| -> Vec<String> {
        let mut a = vec!["demosaic", raw, "--out", &out_exr];
        a.extend_from_slice(extra);
        a.iter().map(|x| x.to_string()).collect()
    };
    let sim_out = s(&d.join("sim.mcap"));
    let simulate = |extra: &[&str]| -> Vec<String> {
        let mut a = vec!["simulate", "--scenario", "chart", "--out", &sim_out];
        a.extend_from_slice(extra);
        a.iter().map(|x| x.to_string()).collect()
    };
    let spectral = |sensor: &str| -> Vec<String> {
        [
            "calibrate",
            "spectral",
            "--sensor",
            sensor,
            "--out",
            &out_toml,
        ]
        .iter()
        .map(|x| x.to_string())
        .collect()
    };
    let with_cal = |c: &str| still(&["--raw", &ok_raw, "--calibration", c]);
    let r = |args: Vec<String>, want: &[&str]| Row {
        args,
        want: want.iter().map(|w| w.to_string()).collect(),
    };

    let rows: Vec<Row> = vec![
        // Raw image files.
        r(demosaic(&cut_png, &[]), &["cut.png", "corrupt"]),
        r(
            demosaic(&rgb_tiff, &[]),
            &["rgb.tiff", "one channel", "has 3"],
        ),
        r(
            demosaic(&rgba_png, &[]),
            &["rgba.png", "one channel", "has 4"],
        ),
        r(demosaic(&pgm_header, &[]), &["header.pgm", "height"]),
        r(demosaic(&pgm_maxval0, &[]), &["maxval0.pgm", "maxval 0"]),
        r(
            demosaic(&pgm_maxval_big, &[]),
            &["maxval70000.pgm", "maxval"],
        ),
        r(demosaic(&pgm_short, &[]), &["short.pgm", "truncated PGM"]),
        r(
            demosaic(&pgm_over, &[]),
            &["over.pgm", "200 at (1, 1)", "maxval 100"],
        ),
        r(demosaic(&pgm_ascii, &[]), &["ascii.pgm", "P5"]),
        r(demosaic(&pgm_huge, &[]), &["huge.pgm"]),
        r(demosaic(&text_raw, &[]), &["notes.png", "not a raw still"]),
        r(demosaic(&empty_raw, &[]), &["empty.pgm", "empty"]),
        r(
            demosaic(&hot, &["--bit-depth", "12"]),
            &["hot12.png", "white level"],
        ),
        r(demosaic(&good, &["--bit-depth", "0"]), &["--bit-depth"]),
        r(demosaic(&good, &["--bit-depth", "17"]), &["--bit-depth"]),
        r(
            still(&["--raw", &format!("{cut_png}@0.01")]),
            &["cut.png", "corrupt"],
        ),
        // Calibration TOML.
        r(with_cal(&unknown_key), &["unknown.toml", "bit_dept"]),
        r(with_cal(&a_3x4), &["a3x4.toml", "a"]),
        r(with_cal(&a_nan), &["anan.toml", "a"]),
        r(with_cal(&lut), &["lut.toml", "monotonic"]),
        r(with_cal(&no_a), &["noa.toml", "a"]),
        r(with_cal(&no_m), &["nom.toml", "m"]),
        r(with_cal(&not_toml), &["syntax.toml", "line"]),
        r(with_cal(&scale0), &["scale0.toml", "scale"]),
        r(with_cal(&unknown_section), &["section.toml", "sensors"]),
        r(with_cal(&s(&d.join("missing.toml"))), &["missing.toml"]),
        // Spectral CSV.
        r(spectral(&short_range), &["range.csv", "400"]),
        r(spectral(&non_numeric), &["cell.csv", "lots"]),
        r(spectral(&bad_header), &["header.csv", "wavelength_nm"]),
        r(spectral(&missing_p), &["nop.csv", "P"]),
        r(spectral(&nan_cell), &["nan.csv", "NaN"]),
        r(spectral(&empty_csv), &["empty.csv"]),
        // MCAP clips.
        r(
            vec!["inspect".into(), not_mcap.clone()],
            &["text.mcap", "not an MCAP"],
        ),
        r(
            vec!["inspect".into(), empty_mcap.clone()],
            &["empty.mcap", "empty"],
        ),
        r(
            vec!["inspect".into(), no_raw.clone()],
            &["noraw.mcap", "/mesopic/raw"],
        ),
        r(vec!["inspect".into(), cut_mcap.clone()], &["cut.mcap"]),
        r(vec!["inspect".into(), magic_only.clone()], &["magic.mcap"]),
        r(
            vec![
                "process".into(),
                not_mcap.clone(),
                "--out".into(),
                out_dir.clone(),
            ],
            &["text.mcap", "not an MCAP"],
        ),
        r(
            vec![
                "process".into(),
                no_raw.clone(),
                "--out".into(),
                out_dir.clone(),
            ],
            &["noraw.mcap", "/mesopic/raw"],
        ),
        r(
            vec![
                "process".into(),
                cut_mcap.clone(),
                "--out".into(),
                out_dir.clone(),
            ],
            &["cut.mcap"],
        ),
        // Command-line values.
        r(simulate(&["--size", "0x0"]), &["--size", "0x0"]),
        r(simulate(&["--size", "13x7"]), &["--size", "13x7"]),
        r(simulate(&["--size", "axb"]), &["--size", "axb"]),
        r(
            still(&["--raw", &format!("{good}@0")]),
            &["--raw", "positive"],
        ),
        r(
            still(&["--raw", &format!("{good}@-1")]),
            &["--raw", "positive"],
        ),
        r(
            still(&["--raw", &format!("{good}@nan")]),
            &["--raw", "positive"],
        ),
        r(still(&["--raw", &good]), &["--raw", "FILE@SECONDS"]),
        r(
            still(&["--raw", &ok_raw, "--adapted-to", "0"]),
            &["--adapted-to"],
        ),
        r(
            still(&["--raw", &ok_raw, "--adapted-to", "-1"]),
            &["--adapted-to"],
        ),
        r(
            still(&["--raw", &ok_raw, "--adapted-to", "nan"]),
            &["--adapted-to"],
        ),
        r(
            simulate(&["--size", "64x48", "--luminance", "0"]),
            &["--luminance"],
        ),
        r(
            simulate(&["--size", "64x48", "--luminance", "-1"]),
            &["--luminance"],
        ),
        r(demosaic(&good, &["--cfa", "PGPR"]), &["PGPR"]),
        r(
            demosaic(&good, &["--cfa", "XGPRGPRPPBPGBPGX"]),
            &["XGPRGPRPPBPGBPGX", "X"],
        ),
        r(demosaic(&good, &["--threads", "0"]), &["--threads"]),
        r(still(&["--raw", &ok_raw, "--threads", "0"]), &["--threads"]),
        r(
            vec![
                "process".into(),
                s(&good_clip),
                "--out".into(),
                out_dir.clone(),
                "--threads".into(),
                "0".into(),
            ],
            &["--threads"],
        ),
        r(
            ["adaptation", "--from", "-1", "--to", "0.01"]
                .iter()
                .map(|x| x.to_string())
                .collect(),
            &["--from"],
        ),
        r(
            ["adaptation", "--from", "100", "--to", "nan"]
                .iter()
                .map(|x| x.to_string())
                .collect(),
            &["--to"],
        ),
    ];
    assert!(rows.len() >= 30, "{} rows", rows.len());

    let mut failures = Vec::new();
    for Row { args, want } in &rows {
        let refs: Vec<&str> = args.iter().map(String::as_str).collect();
        let t = Instant::now();
        let (code, _, err) = common::run(&refs);
        let took = t.elapsed();
        let missing: Vec<&String> = want.iter().filter(|w| !err.contains(w.as_str())).collect();
        let lines = err.trim().lines().count();
        if code != 2 || !missing.is_empty() || lines > 3 || took > ROW_TIMEOUT {
            failures.push(format!(
                "{args:?}: exit {code}, missing {missing:?}, {lines} lines, {took:?}: {err}"
            ));
        }
    }
    assert!(
        failures.is_empty(),
        "{} of {} rows fail:\n{}",
        failures.len(),
        rows.len(),
        failures.join("\n")
    );
}

/// A clip cut after some whole frames is not bad input: `inspect` and `process` recover the
/// whole frames with a warning that says how many (exit 0).
#[test]
fn a_truncated_clip_with_frames_is_a_warning_not_an_error() {
    let d = common::scratch_dir("bad-input-cut");
    let path = d.join("good.mcap");
    let bytes = clip(&path);
    let cut = d.join("cut-frames.mcap");
    // Cut in the summary: every frame is whole.
    std::fs::write(&cut, &bytes[..bytes.len() - 60]).unwrap();
    let (code, out, err) = common::run(&["inspect", &s(&cut), "--json"]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["frames"], 3);
    assert_eq!(v["recovered_from_truncation"], true);
    assert!(
        err.contains("warning") && err.contains("3 whole frames"),
        "{err}"
    );
    let frames = d.join("frames");
    let (code, _, err) = common::run(&["process", &s(&cut), "--out", &format!("{}/", s(&frames))]);
    assert_eq!(code, 0, "{err}");
    assert!(err.contains("warning"), "{err}");
    let pngs = std::fs::read_dir(&frames).unwrap().count();
    assert_eq!(pngs, 3);
}
