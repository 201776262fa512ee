//! `mesopic record` and `mesopic process --out OUT.mcap` as processes: SIGINT or SIGTERM
//! during `record` leaves a valid, finished MCAP with every frame captured before the signal
//! (checked with `mesopic inspect --json` and with the official Python `mcap` reader);
//! `--frames` and `--duration` record that many frames; `--bracket auto` re-brackets when the
//! balcony door opens; `process` to MCAP then `inspect` shows the processed and telemetry
//! channels with the right counts; bad input exits 2.

mod common;

use common::{mesopic, run};
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn dir(name: &str) -> common::Scratch {
    let d = common::scratch_dir(&format!("cli-record-{name}"));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn inspect(clip: &Path) -> serde_json::Value {
    let (code, out, err) = run(&["inspect", s(clip), "--json"]);
    assert_eq!(code, 0, "inspect {}: {err}", clip.display());
    serde_json::from_str(&out).unwrap()
}

/// The official Python reader's view (platform/tests/read_clip.py): message counts per topic,
/// schemas, the summary's message count, and raw frame `n` decoded.
fn python_read(clip: &Path, n: u64) -> serde_json::Value {
    let script = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../platform/tests/read_clip.py"
    );
    let samples = clip.with_extension("u16");
    let out = Command::new("python3")
        .arg(script)
        .arg(clip)
        .arg(n.to_string())
        .arg(&samples)
        .output()
        .unwrap_or_else(|e| panic!("cannot run python3 ({e}): install it and `pip install mcap`"));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !err.contains("MISSING_MCAP_MODULE"),
        "python3 has no `mcap` module: `pip install mcap` (PyPI); CI installs it. {err}"
    );
    assert!(out.status.success(), "read_clip.py failed: {err}");
    serde_json::from_slice(&out.stdout).unwrap()
}

/// Starts `record` until a signal, waits for `min_frames` written (from its status lines),
/// sends `signal`, and returns its `--json` summary.
fn record_until(signal: libc::c_int, clip: &Path, min_frames: u64) -> serde_json::Value {
    let mut child = mesopic()
        .args(["record", "--source", "sim:moonlight", "--size", "48x32"])
        .args(["--fps", "30", "--out", s(clip), "--json"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = child.stderr.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    let reader = std::thread::spawn(move || {
        let mut all = String::new();
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            // Status lines: "mesopic: 1.0 s: 31 frames written, ..."
            if let Some(n) = line
                .split(": ")
                .nth(2)
                .and_then(|t| t.split(' ').next())
                .and_then(|n| n.parse::<u64>().ok())
            {
                let _ = tx.send(n);
            }
            all.push_str(&line);
            all.push('\n');
        }
        all
    });
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        match rx.recv_timeout(Duration::from_millis(200)) {
            Ok(n) if n >= min_frames => break,
            _ if Instant::now() > deadline => {
                let _ = child.kill();
                panic!("record wrote fewer than {min_frames} frames in 60 s");
            }
            _ => {}
        }
    }
    // SAFETY: signals our own child by its pid.
    assert_eq!(unsafe { libc::kill(child.id() as libc::pid_t, signal) }, 0);
    let out = child.wait_with_output().unwrap();
    let err = reader.join().unwrap();
    assert!(out.status.success(), "record after the signal: {err}");
    assert!(!err.contains("panicked"), "{err}");
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("no JSON summary ({e}): {err}"))
}

#[test]
fn a_signal_during_record_leaves_a_valid_clip_with_every_frame_captured() {
    let d = dir("signal");
    for (sig, name) in [(libc::SIGINT, "SIGINT"), (libc::SIGTERM, "SIGTERM")] {
        let clip = d.join(format!("{name}.mcap"));
        let v = record_until(sig, &clip, 20);
        assert_eq!(v["ended"], name, "{v}");
        let captured = v["captured"].as_u64().unwrap();
        assert!(captured >= 20, "{v}");
        assert_eq!(
            v["written"], captured,
            "every captured frame is written: {v}"
        );
        assert_eq!(v["dropped"], 0, "{v}");
        // inspect: the frames, contiguous from 0, both channels, not truncated.
        let i = inspect(&clip);
        assert_eq!(i["frames"], captured, "{i}");
        assert_eq!(i["first_sequence"], 0);
        assert_eq!(i["last_sequence"], captured - 1);
        assert_eq!(i["dropped"], 0);
        assert_eq!(i["recovered_from_truncation"], false, "{i}");
        assert_eq!(i["channels"]["/mesopic/raw"], captured);
        assert_eq!(i["channels"]["/mesopic/telemetry"], captured);
        assert_eq!(i["metadata"]["generator"], "mesopic record");
        // The official Python reader: same counts, a summary (the clip was finished), and the
        // last frame captured before the signal decodes.
        let p = python_read(&clip, captured - 1);
        assert_eq!(p["counts"]["/mesopic/raw"], captured, "{p}");
        assert_eq!(p["statistics_message_count"], 2 * captured, "{p}");
        assert_eq!(p["frame"]["sequence"], captured - 1);
        assert_eq!(p["frame"]["width"], 48);
    }
}

#[test]
fn frames_and_duration_record_that_many_frames() {
    let d = dir("count");
    let rec = |extra: &[&str], name: &str| {
        let clip = d.join(name);
        let mut a = vec![
            "record",
            "--source",
            "sim:chart",
            "--size",
            "32x16",
            "--pace",
            "fast",
            "--no-telemetry",
            "--out",
            s(&clip),
        ];
        a.extend_from_slice(extra);
        let (code, _, err) = run(&a);
        assert_eq!(code, 0, "{a:?}: {err}");
        inspect(&clip)
    };
    let i = rec(&["--frames", "7"], "seven.mcap");
    assert_eq!(i["frames"], 7);
    assert_eq!(i["channels"], serde_json::json!({"/mesopic/raw": 7}));
    // 0.5 s at 20 fps.
    let i = rec(&["--duration", "0.5", "--fps", "20"], "half.mcap");
    assert_eq!(i["frames"], 10);
    assert!(
        (i["duration_s"].as_f64().unwrap() - 0.5).abs() < 1e-6,
        "{i}"
    );
    // A fixed bracket cycles through the recorded exposures.
    let i = rec(
        &["--frames", "6", "--bracket", "0.001,0.008,0.03"],
        "br.mcap",
    );
    assert_eq!(i["exposures_s"], serde_json::json!([0.001, 0.008, 0.03]));
    assert_eq!(i["bracket_count"], 3);
}

#[test]
fn auto_bracket_rebrackets_when_the_balcony_door_opens() {
    let d = dir("auto");
    let clip = d.join("balcony.mcap");
    // 10 fps at 10x: the door opens at 20 s of scene, frame 10; 4 s of video, 40 s of scene.
    let (code, out, err) = run(&[
        "record",
        "--source",
        "sim:balcony",
        "--size",
        "64x48",
        "--fps",
        "10",
        "--time-scale",
        "10",
        "--duration",
        "4",
        "--pace",
        "fast",
        "--bracket",
        "auto",
        "--out",
        s(&clip),
        "--json",
    ]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert!(v["bracket_changes"].as_u64().unwrap() >= 2, "{v}");
    // The dim room (0.1 cd/m^2) wants the longest exposures, daylight (3000) the shortest:
    // the effective exposures span far more than the 4 exposures x 3 stops of one bracket.
    let r = &v["exposure_range_s"];
    let ratio = r[1].as_f64().unwrap() / r[0].as_f64().unwrap();
    assert!(ratio > 1000.0, "{v}");
}

#[test]
fn process_to_mcap_then_inspect_shows_processed_and_telemetry() {
    let d = dir("process");
    let clip = d.join("in.mcap");
    let (code, _, err) = run(&[
        "record",
        "--source",
        "sim:chart",
        "--size",
        "48x32",
        "--bracket",
        "0.004,0.03",
        "--frames",
        "9",
        "--pace",
        "fast",
        "--out",
        s(&clip),
    ]);
    assert_eq!(code, 0, "{err}");
    let out = d.join("out.mcap");
    let (code, _, err) = run(&["process", s(&clip), "--out", s(&out), "--side-by-side"]);
    assert_eq!(code, 0, "{err}");
    let i = inspect(&out);
    assert_eq!(i["frames"], 9);
    assert_eq!(i["channels"]["/mesopic/raw"], 9);
    assert_eq!(i["channels"]["/mesopic/processed"], 9);
    assert_eq!(i["channels"]["/mesopic/telemetry"], 9);
    assert_eq!(i["exposures_s"], serde_json::json!([0.004, 0.03]));
    assert_eq!(i["metadata"]["processed_from"], s(&clip));
    assert_eq!(i["metadata"]["sensor"], "simulated");
    let p = python_read(&out, 4);
    assert_eq!(
        p["schemas"]["/mesopic/processed"],
        serde_json::json!(["foxglove.RawImage", "jsonschema", "json"])
    );
    assert_eq!(p["counts"]["/mesopic/telemetry"], 9);
    assert_eq!(p["frame"]["sequence"], 4, "raw frames copied through");
    // The telemetry holds the viewer's state, the goal and the stage times of each frame.
    let script = "import json,sys\nfrom mcap.reader import make_reader\n\
                  r=make_reader(open(sys.argv[1],'rb'))\n\
                  print(json.dumps([json.loads(m.data) for _,_,m in \
                  r.iter_messages(topics=['/mesopic/telemetry'])]))";
    let t = Command::new("python3")
        .args(["-c", script, s(&out)])
        .output()
        .unwrap();
    assert!(t.status.success(), "{}", String::from_utf8_lossy(&t.stderr));
    let t: serde_json::Value = serde_json::from_slice(&t.stdout).unwrap();
    let t = t.as_array().unwrap();
    assert_eq!(t.len(), 9);
    for (k, m) in t.iter().enumerate() {
        assert_eq!(m["sequence"], k as u64, "{m}");
        for key in ["l_cones", "l_rods", "goal_cones", "goal_rods"] {
            assert!(m[key].as_f64().unwrap() > 0.0, "{key}: {m}");
        }
        assert!(m["stages_ms"]["demosaic"].as_f64().unwrap() > 0.0, "{m}");
        assert!(m["stages_ms"]["process"].as_f64().unwrap() > 0.0, "{m}");
        assert_eq!(m["dropped"], 0);
    }
    // The raw frames are copied bit for bit (read_clip.py wrote frame 4 of each to NAME.u16).
    let a = python_read(&clip, 4);
    let samples = |p: &Path| std::fs::read(p.with_extension("u16")).unwrap();
    assert_eq!(samples(&clip), samples(&out));
    assert_eq!(a["frame"], p["frame"]);
}

#[test]
fn bad_input_exits_2() {
    let d = dir("bad");
    let out = d.join("x.mcap");
    let cfg = d.join("rec.toml");
    std::fs::write(&cfg, "frames = 3\nduration = 2\n").unwrap();
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (vec!["--frames", "0"], "--frames"),
        (vec!["--bracket", "0.01,0"], "--bracket"),
        (vec!["--bracket", "0"], "--bracket"),
        (vec!["--duration", "0"], "--duration"),
        (vec!["--source", "ftp:x"], "unknown source scheme"),
        (vec!["--config", s(&cfg)], "rec.toml"),
    ];
    for (rest, needle) in cases {
        let mut a = vec!["record", "--size", "32x16", "--out", s(&out)];
        a.extend(rest);
        let (code, _, err) = run(&a);
        assert_eq!(code, 2, "{a:?}: {err}");
        assert_eq!(err.lines().count(), 1, "{a:?}: {err}");
        assert!(
            err.contains(needle),
            "{a:?}: {err:?} should mention {needle:?}"
        );
    }
    let (code, _, err) = run(&["record", "--source", "sim:chart"]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--out"), "{err}");
    // Recording a clip over itself is refused before the file is touched.
    let clip = d.join("keep.mcap");
    let (code, _, err) = run(&[
        "record",
        "--source",
        "sim:chart",
        "--size",
        "32x16",
        "--frames",
        "3",
        "--pace",
        "fast",
        "--out",
        s(&clip),
    ]);
    assert_eq!(code, 0, "{err}");
    let before = std::fs::read(&clip).unwrap();
    let src = format!("clip:{}", s(&clip));
    for args in [
        vec!["record", "--source", &src, "--out", s(&clip)],
        vec![
            "run",
            "--source",
            &src,
            "--display",
            "none",
            "--record",
            s(&clip),
        ],
    ] {
        let (code, _, err) = run(&args);
        assert_eq!(code, 2, "{args:?}: {err}");
        assert!(err.contains("the clip being read"), "{err}");
    }
    assert_eq!(std::fs::read(&clip).unwrap(), before);
}
