//! `mesopic simulate` and `mesopic inspect` run as processes: the JSON contract of cli.md, the
//! frame counts implied by duration, fps and time scale, determinism for a seed, gaps and
//! truncation reported, and a table of bad inputs, each exit code 2 with one clear line.

mod common;

use mesopic_pipeline::{CfaTile, FrameMeta};
use mesopic_platform::recording::{ClipWriter, RecordingOptions};
use mesopic_platform::{FrameFormat, FrameInfo, RawFrameBuf};
use std::path::Path;

fn dir() -> common::Scratch {
    common::scratch_dir("cli-clips")
}

use common::run;

fn inspect_json(path: &Path) -> (serde_json::Value, String) {
    let (code, out, err) = run(&["inspect", path.to_str().unwrap(), "--json"]);
    assert_eq!(code, 0, "{err}");
    (serde_json::from_str(&out).unwrap(), err)
}

#[test]
fn simulate_then_inspect_reports_the_clip_contract() {
    let d = dir();
    let clip = d.join("chart.mcap");
    let (code, _, err) = run(&[
        "simulate",
        "--scenario",
        "chart",
        "--out",
        clip.to_str().unwrap(),
        "--size",
        "64x48",
        "--duration",
        "1.5",
        "--fps",
        "20",
        "--bracket",
        "0.001,0.004,0.016",
        "--luminance",
        "10",
        "--illuminant",
        "4100K",
    ]);
    assert_eq!(code, 0, "{err}");
    let (v, _) = inspect_json(&clip);
    // 1.5 s at 20 fps in real time: 30 frames spanning 1.45 s, lasting 1.5 s.
    assert_eq!(v["frames"], 30);
    assert!(
        (v["duration_s"].as_f64().unwrap() - 1.5).abs() < 1e-6,
        "{v}"
    );
    assert_eq!(v["width"], 64);
    assert_eq!(v["height"], 48);
    assert_eq!(v["channels"]["/mesopic/raw"], 30);
    assert_eq!(v["channels"]["/mesopic/scene"], 30);
    assert_eq!(v["exposures_s"], serde_json::json!([0.001, 0.004, 0.016]));
    assert_eq!(v["dropped"], 0);
    assert_eq!(v["recovered_from_truncation"], false);
    assert_eq!(v["bracket_count"], 3);
    assert_eq!(v["metadata"]["scenario"], "chart");
    assert_eq!(v["metadata"]["illuminant"], "4100K");
    // The text form names the same facts.
    let (code, text, _) = run(&["inspect", clip.to_str().unwrap()]);
    assert_eq!(code, 0);
    assert!(
        text.contains("30 frames") && text.contains("64x48"),
        "{text}"
    );
    assert!(text.contains("/mesopic/raw 30"), "{text}");
}

#[test]
fn every_scenario_gives_duration_times_fps_over_time_scale_frames() {
    let d = dir();
    for (scenario, duration, fps, scale, want) in [
        ("dark-room", "600", "2", "60", 20),
        ("balcony", "2", "5", "1", 10),
        ("sunset", "7200", "1", "600", 12),
        ("moonlight", "1", "8", "1", 8),
    ] {
        let clip = d.join(format!("{scenario}.mcap"));
        let (code, _, err) = run(&[
            "simulate",
            "--scenario",
            scenario,
            "--out",
            clip.to_str().unwrap(),
            "--size",
            "96x56",
            "--duration",
            duration,
            "--fps",
            fps,
            "--time-scale",
            scale,
        ]);
        assert_eq!(code, 0, "{scenario}: {err}");
        let (v, _) = inspect_json(&clip);
        assert_eq!(v["frames"], want, "{scenario}");
        // Timestamps are scene time: the clip covers the scene duration.
        let dur = v["duration_s"].as_f64().unwrap();
        let want_dur: f64 = duration.parse().unwrap();
        assert!((dur / want_dur - 1.0).abs() < 1e-6, "{scenario}: {dur}");
        assert_eq!(v["metadata"]["scenario"], scenario);
    }
}

#[test]
fn the_same_seed_gives_the_same_clip() {
    let d = dir();
    let make = |name: &str, seed: &str| {
        let clip = d.join(name);
        let (code, _, err) = run(&[
            "simulate",
            "--scenario",
            "moonlight",
            "--out",
            clip.to_str().unwrap(),
            "--size",
            "64x48",
            "--duration",
            "0.5",
            "--seed",
            seed,
            "--salt-pepper",
            "0.001",
        ]);
        assert_eq!(code, 0, "{err}");
        std::fs::read(clip).unwrap()
    };
    let a = make("s5a.mcap", "5");
    assert_eq!(a, make("s5b.mcap", "5"), "same seed, same bytes");
    assert_ne!(a, make("s6.mcap", "6"));
}

fn format() -> FrameFormat {
    FrameFormat {
        width: 16,
        height: 8,
        bit_depth: 12,
        black_level: 64,
        white_level: 4095,
        cfa: CfaTile::default(),
    }
}

#[test]
fn inspect_reports_gaps_in_sequence_numbers() {
    let d = dir();
    let clip = d.join("gaps.mcap");
    let mut w = ClipWriter::create(&clip, format(), &RecordingOptions::default()).unwrap();
    let buf = RawFrameBuf::new(format());
    for seq in [0u64, 1, 2, 3, 7, 8, 9] {
        let info = FrameInfo {
            meta: FrameMeta {
                sequence: seq,
                timestamp_ns: seq * 100_000_000,
                exposure_s: 0.01,
                analogue_gain: 1.0,
            },
            bracket_index: 0,
            bracket_count: 1,
        };
        w.write_raw(&buf, &info).unwrap();
    }
    w.finish().unwrap();
    let (v, _) = inspect_json(&clip);
    assert_eq!(v["frames"], 7);
    // 4, 5 and 6 are missing.
    assert_eq!(v["dropped"], 3);
    assert_eq!(v["gaps"], serde_json::json!([{"after": 3, "missing": 3}]));
    let (_, text, _) = run(&["inspect", clip.to_str().unwrap()]);
    assert!(
        text.contains("dropped: 3") && text.contains("3 after 3"),
        "{text}"
    );
}

#[test]
fn a_truncated_clip_is_a_warning_with_the_frames_recovered() {
    let d = dir();
    let clip = d.join("long.mcap");
    let (code, _, err) = run(&[
        "simulate",
        "--scenario",
        "balcony",
        "--out",
        clip.to_str().unwrap(),
        "--size",
        "64x48",
        "--duration",
        "2",
    ]);
    assert_eq!(code, 0, "{err}");
    let bytes = std::fs::read(&clip).unwrap();
    let cut = d.join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 3 / 5]).unwrap();
    let (v, err) = inspect_json(&cut);
    let n = v["frames"].as_u64().unwrap();
    assert!(n > 5 && n < 20, "{n} of 20 frames");
    assert_eq!(v["recovered_from_truncation"], true);
    assert!(
        err.contains("warning") && err.contains(&format!("recovered {n} whole frames")),
        "{err}"
    );
    // Sequence numbers of what was recovered are contiguous from 0: nothing is reported dropped.
    assert_eq!(v["dropped"], 0);
    assert_eq!(v["last_sequence"], n - 1);
}

/// A minimal valid MCAP file with one `/imu` channel and no raw frames, written by hand from the
/// MCAP specification (header, channel, data end, footer).
fn mcap_without_raw(path: &Path) {
    fn record(out: &mut Vec<u8>, op: u8, body: &[u8]) {
        out.push(op);
        out.extend_from_slice(&(body.len() as u64).to_le_bytes());
        out.extend_from_slice(body);
    }
    fn string(out: &mut Vec<u8>, s: &str) {
        out.extend_from_slice(&(s.len() as u32).to_le_bytes());
        out.extend_from_slice(s.as_bytes());
    }
    let magic = b"\x89MCAP0\r\n";
    let mut f = magic.to_vec();
    let mut header = Vec::new();
    string(&mut header, "");
    string(&mut header, "hand-made");
    record(&mut f, 0x01, &header);
    let mut channel = Vec::new();
    channel.extend_from_slice(&1u16.to_le_bytes());
    channel.extend_from_slice(&0u16.to_le_bytes());
    string(&mut channel, "/imu");
    string(&mut channel, "json");
    channel.extend_from_slice(&0u32.to_le_bytes());
    record(&mut f, 0x04, &channel);
    record(&mut f, 0x0F, &0u32.to_le_bytes());
    let mut footer = Vec::new();
    footer.extend_from_slice(&0u64.to_le_bytes());
    footer.extend_from_slice(&0u64.to_le_bytes());
    footer.extend_from_slice(&0u32.to_le_bytes());
    record(&mut f, 0x02, &footer);
    f.extend_from_slice(magic);
    std::fs::write(path, f).unwrap();
}

#[test]
fn bad_inputs_are_one_clear_line_and_exit_code_2() {
    let d = dir();
    let out = d.join("bad.mcap");
    let o = out.to_str().unwrap();
    let text = d.join("text.mcap");
    std::fs::write(&text, "this is not a clip at all").unwrap();
    let imu = d.join("imu.mcap");
    mcap_without_raw(&imu);
    let missing = d.join("missing.mcap");
    let sim = |extra: &[&str]| {
        let mut a = vec!["simulate", "--scenario", "chart", "--out", o];
        if !extra.contains(&"--size") {
            a.extend_from_slice(&["--size", "64x48"]);
        }
        a.extend_from_slice(extra);
        a.iter().map(|s| s.to_string()).collect::<Vec<_>>()
    };
    let cases: Vec<(Vec<String>, &str)> = vec![
        (
            vec!["simulate", "--scenario", "kitchen", "--out", o]
                .into_iter()
                .map(String::from)
                .collect(),
            "unknown scenario \"kitchen\"",
        ),
        (sim(&["--size", "13x7"]), "multiple of 4"),
        (sim(&["--size", "big"]), "WIDTHxHEIGHT"),
        (sim(&["--size", "8x8"]), "from 16"),
        (sim(&["--fps", "0"]), "--fps"),
        (sim(&["--fps", "fast"]), "expected a number"),
        (sim(&["--duration", "-3"]), "--duration"),
        (sim(&["--duration", "0.01"]), "gives no frame"),
        (sim(&["--bracket", "0.001,0.5"]), "longer than"),
        (sim(&["--bracket", "0.001,zero"]), "--bracket"),
        (sim(&["--bracket", "1e-7"]), "shorter than"),
        (sim(&["--illuminant", "purple"]), "--illuminant"),
        (sim(&["--luminance", "-1"]), "--luminance"),
        (sim(&["--seed", "-1"]), "--seed"),
        (sim(&["--camera-motion", "spin"]), "camera motion"),
        (sim(&["--salt-pepper", "0.9"]), "salt-and-pepper"),
        (
            vec!["inspect".into(), text.to_str().unwrap().into()],
            "not an MCAP file",
        ),
        (
            vec!["inspect".into(), imu.to_str().unwrap().into()],
            "no /mesopic/raw channel",
        ),
        (
            vec!["inspect".into(), missing.to_str().unwrap().into()],
            "cannot open",
        ),
    ];
    for (args, want) in cases {
        let refs: Vec<&str> = args.iter().map(|s| s.as_str()).collect();
        let (code, _, err) = run(&refs);
        assert_eq!(code, 2, "{args:?}: {err}");
        assert!(err.contains(want), "{args:?}: expected {want:?} in {err:?}");
        assert_eq!(err.trim().lines().count(), 1, "{args:?}: one line: {err}");
    }
    // The channel list names what the file does hold.
    let (_, _, err) = run(&["inspect", imu.to_str().unwrap()]);
    assert!(err.contains("/imu"), "{err}");
}
