//! `mesopic process` and `mesopic run` as processes: ffprobe (Debian's ffmpeg) reads the Y4M
//! output with the right size, frame count and frame rate; a clip with a gap is processed over
//! the real time step (the viewer ends where a gap-free clip of the same span ends, not where
//! a clip of the same frame count does); a truncated clip is processed up to its last whole
//! frame with a warning; `run` writes N PNG frames of the source's size; bad inputs exit 2
//! with one clear line.

mod common;

use common::mesopic as bin;
use mesopic_pipeline::{CfaTile, FrameMeta};
use mesopic_platform::recording::{ClipWriter, RecordingOptions};
use mesopic_platform::{FrameFormat, FrameInfo, RawFrameBuf};
use std::path::Path;

/// A fresh, empty scratch folder per test.
fn dir(name: &str) -> common::Scratch {
    let d = common::scratch_dir(&format!("cli-process-{name}"));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

use common::{ffprobe, run};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn simulate(out: &Path, scenario: &str, size: &str, duration: &str, fps: &str) {
    let (code, _, err) = run(&[
        "simulate",
        "--scenario",
        scenario,
        "--out",
        s(out),
        "--size",
        size,
        "--duration",
        duration,
        "--fps",
        fps,
    ]);
    assert_eq!(code, 0, "{err}");
}

#[test]
fn ffprobe_reads_the_y4m_with_the_right_size_frames_and_rate() {
    let d = dir("y4m");
    let clip = d.join("balcony.mcap");
    // 1.2 s at 25 fps: 30 frames.
    simulate(&clip, "balcony", "64x48", "1.2", "25");
    let y4m = d.join("out.y4m");
    let (code, _, err) = run(&["process", s(&clip), "--out", s(&y4m)]);
    assert_eq!(code, 0, "{err}");
    assert_eq!(
        ffprobe(&y4m),
        (64, 48, 30, "25/1".to_string(), "yuv444p/pc".to_string())
    );
    // Side by side doubles the width; 4:2:0 JPEG chroma, full range
    // like 4:4:4.
    let wide = d.join("wide.y4m");
    let (code, _, err) = run(&[
        "process",
        s(&clip),
        "--out",
        s(&wide),
        "--side-by-side",
        "--chroma",
        "420jpeg",
        "--mode",
        "scotopic",
    ]);
    assert_eq!(code, 0, "{err}");
    assert_eq!(
        ffprobe(&wide),
        (128, 48, 30, "25/1".to_string(), "yuv420p/pc".to_string())
    );
    // A timelapse (dark-room: 10 fps at 60x, frames stamped 6 s apart in scene time) plays
    // at its 10 fps: 120 s of scene are 20 frames.
    let lapse = d.join("dark.mcap");
    simulate(&lapse, "dark-room", "64x48", "120", "10");
    let lapse_y4m = d.join("dark.y4m");
    let (code, _, err) = run(&["process", s(&lapse), "--out", s(&lapse_y4m)]);
    assert_eq!(code, 0, "{err}");
    assert_eq!(
        ffprobe(&lapse_y4m),
        (64, 48, 20, "10/1".to_string(), "yuv444p/pc".to_string())
    );
    // Y4M on stdout is the same stream byte for byte.
    let out = bin()
        .args(["process", s(&clip), "--out", "-"])
        .output()
        .unwrap();
    assert!(out.status.success());
    assert_eq!(out.stdout, std::fs::read(&y4m).unwrap());
}

fn tiny_format() -> FrameFormat {
    FrameFormat {
        width: 32,
        height: 16,
        bit_depth: 12,
        black_level: 64,
        white_level: 4095,
        cfa: CfaTile::default(),
    }
}

/// A uniform grey clip, one frame per sequence number in `seqs`, 0.1 s apart by sequence.
fn uniform_clip(path: &Path, seqs: &[u64]) {
    uniform_bracket_clip(path, seqs, 1);
}

/// Like [`uniform_clip`], every frame claiming to be part of a bracket of `count` (all at the
/// same exposure).
fn uniform_bracket_clip(path: &Path, seqs: &[u64], count: u8) {
    let mut w = ClipWriter::create(path, tiny_format(), &RecordingOptions::default()).unwrap();
    let mut buf = RawFrameBuf::new(tiny_format());
    buf.data_mut().fill(2000);
    for &seq in seqs {
        let info = FrameInfo {
            meta: FrameMeta {
                sequence: seq,
                timestamp_ns: seq * 100_000_000,
                exposure_s: 0.01,
                analogue_gain: 1.0,
            },
            bracket_index: (seq % u64::from(count)) as u8,
            bracket_count: count,
        };
        w.write_raw(&buf, &info).unwrap();
    }
    w.finish().unwrap();
}

fn process_json(clip: &Path, out: &Path) -> serde_json::Value {
    // The viewer starts dark-adapted and adapts to the grey field over the clip's time.
    let (code, stdout, err) = run(&[
        "process",
        s(clip),
        "--out",
        s(out),
        "--start",
        "adapted-to:0.001",
        "--time-scale",
        "20",
        "--json",
    ]);
    assert_eq!(code, 0, "{err}");
    serde_json::from_str(&stdout).unwrap()
}

#[test]
fn a_clip_with_a_gap_is_processed_over_the_real_time_step() {
    let d = dir("gap");
    let gap = d.join("gap.mcap");
    let full = d.join("full.mcap");
    let short = d.join("short.mcap");
    // 4, 5 and 6 missing: 7 frames over 0.9 s.
    uniform_clip(&gap, &[0, 1, 2, 3, 7, 8, 9]);
    // The same span without the gap, and the same frame count without the gap (0.6 s).
    uniform_clip(&full, &(0..10).collect::<Vec<_>>());
    uniform_clip(&short, &(0..7).collect::<Vec<_>>());
    let frames = d.join("frames/");
    let g = process_json(&gap, &frames);
    assert_eq!(g["frames"], 7);
    assert_eq!(g["dropped"], 3);
    // The nominal rate comes from sequence numbers over time: the gap does not lower it.
    assert_eq!(g["frame_rate"], "10/1");
    let n = std::fs::read_dir(&frames).unwrap().count();
    assert_eq!(n, 7, "one PNG per frame");
    let f = process_json(&full, &d.join("full.y4m"));
    let sh = process_json(&short, &d.join("short.y4m"));
    let (lg, lf, ls) = (
        g["l_cones"].as_f64().unwrap(),
        f["l_cones"].as_f64().unwrap(),
        sh["l_cones"].as_f64().unwrap(),
    );
    let goal = g["goal_cones"].as_f64().unwrap();
    // Still adapting upwards towards the field's goal at the end.
    assert!(ls < lf && lf <= goal * 1.001, "{ls} {lf} {goal}");
    // Over the gap the viewer adapted for the real 0.3 s: it ends where the gap-free clip of
    // the same span ends (to 2% in log), well past where a clip of 7 frames ends.
    let log = |a: f64, b: f64| (a.ln() - b.ln()).abs();
    assert!(log(lg, lf) < 0.02 * log(lf, 0.001), "gap {lg} vs full {lf}");
    assert!(
        log(lg, ls) > 5.0 * log(lg, lf),
        "gap {lg} short {ls} full {lf}"
    );
}

#[test]
fn a_bracket_that_repeats_its_exposure_falls_back_to_single_frames() {
    let d = dir("repeat");
    let clip = d.join("repeat.mcap");
    // A "bracket" of 3 whose exposures are all 10 ms: they cannot be merged.
    uniform_bracket_clip(&clip, &(0..12).collect::<Vec<_>>(), 3);
    let v = process_json(&clip, &d.join("r.y4m"));
    assert_eq!(v["frames"], 12);
    // The first conflict rebuilds the window, the second (within one bracket) switches to
    // single exposures for good: 2 rebuilds, not one every few frames.
    assert_eq!(v["rebuilds"], 2, "{v}");
    assert_eq!(ffprobe(&d.join("r.y4m")).2, 12);
}

#[test]
fn a_truncated_clip_is_processed_up_to_its_last_whole_frame() {
    let d = dir("cut");
    let clip = d.join("long.mcap");
    simulate(&clip, "balcony", "64x48", "2", "10");
    let bytes = std::fs::read(&clip).unwrap();
    let cut = d.join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 3 / 5]).unwrap();
    let y4m = d.join("cut.y4m");
    let (code, stdout, err) = run(&["process", s(&cut), "--out", s(&y4m), "--json"]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    let n = v["frames"].as_u64().unwrap();
    assert!(n > 5 && n < 20, "{n} of 20 frames");
    assert_eq!(v["recovered_from_truncation"], true);
    assert!(
        err.contains("warning") && err.contains(&format!("processed the {n} whole frames")),
        "{err}"
    );
    assert_eq!(ffprobe(&y4m).2, n);
}

#[test]
fn run_writes_n_png_frames_of_the_source_size() {
    let d = dir("run");
    let out = d.join("pngs");
    let (code, _, err) = run(&[
        "run",
        "--source",
        "sim:dark-room",
        "--size",
        "64x48",
        "--frames",
        "5",
        // Nothing dropped however slowly the machine renders (realtime pacing drops a frame
        // when the pipeline falls behind the virtual camera, as it can under qemu-user).
        "--pace",
        "fast",
        "--display",
        &format!("png:{}", s(&out)),
    ]);
    assert_eq!(code, 0, "{err}");
    let mut names: Vec<String> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    let want: Vec<String> = (0..5).map(|i| format!("frame_{i:06}.png")).collect();
    assert_eq!(names, want);
    for n in &names {
        let img = image::open(out.join(n)).unwrap();
        assert_eq!((img.width(), img.height()), (64, 48), "{n}");
    }
    // From a clip to Y4M, stopping at the clip's end before --frames.
    let clip = d.join("clip.mcap");
    simulate(&clip, "moonlight", "32x32", "0.8", "10");
    let y4m = d.join("run.y4m");
    let (code, _, err) = run(&[
        "run",
        "--source",
        &format!("clip:{}", s(&clip)),
        "--display",
        &format!("y4m:{}", s(&y4m)),
        "--frames",
        "50",
    ]);
    assert_eq!(code, 0, "{err}");
    assert_eq!(
        ffprobe(&y4m),
        (32, 32, 8, "10/1".to_string(), "yuv444p/pc".to_string())
    );
}

#[test]
fn bad_inputs_exit_2_with_one_clear_line() {
    let d = dir("bad");
    let not_mcap = d.join("notes.mcap");
    std::fs::write(&not_mcap, "these are not the frames you are looking for\n").unwrap();
    let good = d.join("good.mcap");
    uniform_clip(&good, &[0, 1]);
    let out = d.join("o.y4m");
    let cases: Vec<(Vec<String>, &str)> = vec![
        (
            vec![
                "process".into(),
                s(&not_mcap).into(),
                "--out".into(),
                s(&out).into(),
            ],
            "not an MCAP",
        ),
        (
            vec![
                "process".into(),
                s(&d.join("missing.mcap")).into(),
                "--out".into(),
                s(&out).into(),
            ],
            "missing.mcap",
        ),
        (
            vec![
                "process".into(),
                s(&good).into(),
                "--out".into(),
                "x.txt".into(),
            ],
            "x.txt",
        ),
        (
            vec![
                "process".into(),
                s(&good).into(),
                "--out".into(),
                s(&out).into(),
                "--start".into(),
                "sunny".into(),
            ],
            "--start",
        ),
        (
            vec![
                "process".into(),
                s(&good).into(),
                "--out".into(),
                s(&out).into(),
                "--time-scale".into(),
                "-3".into(),
            ],
            "--time-scale",
        ),
        (
            vec!["run".into(), "--source".into(), "sim:volcano".into()],
            "unknown scenario",
        ),
        (
            vec!["run".into(), "--source".into(), "aravis:192.168.1.9".into()],
            "not built in this binary (cargo feature `aravis`",
        ),
        (
            vec!["run".into(), "--source".into(), "v4l2:/dev/video0".into()],
            "cargo feature `v4l2`",
        ),
        (
            vec!["run".into(), "--source".into(), "rtsp://cam".into()],
            "unknown source scheme",
        ),
        (
            vec!["run".into(), "--frames".into(), "0".into()],
            "--frames",
        ),
        (
            vec!["run".into(), "--display".into(), "jpeg:x".into()],
            "--display",
        ),
        (
            vec![
                "run".into(),
                "--source".into(),
                format!("clip:{}", s(&not_mcap)),
            ],
            "not an MCAP",
        ),
    ];
    for (args, needle) in cases {
        let a: Vec<&str> = args.iter().map(String::as_str).collect();
        let (code, _, err) = run(&a);
        assert_eq!(code, 2, "{a:?}: {err}");
        let lines: Vec<&str> = err.lines().collect();
        assert_eq!(lines.len(), 1, "{a:?}: one line expected: {err}");
        assert!(
            err.to_lowercase().contains(&needle.to_lowercase()),
            "{a:?}: {err:?} should mention {needle:?}"
        );
    }
}
