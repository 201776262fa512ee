//! `mesopic run` as a process: a clip through the pipeline to Y4M read back by ffprobe (frames,
//! size, rate); latency and drop accounting under an artificially slow sink (the hidden test
//! aid `--sink-delay-ms`); the framebuffer sink on a file holds the same pixels as the PNG
//! sink; `--record` writes the raw, processed and telemetry channels; `--config RUN.toml`
//! sets options and flags override it; every sink and the recorder allocate nothing per frame
//! (the run's own counting allocator, `allocations_per_frame`); bad input (an unknown source scheme, a config with an
//! unknown key or a wrong type, `--frames 0`, a zero exposure) exits 2 naming the problem.

mod common;

use common::{mesopic, run};
use std::path::Path;

/// A fresh, empty scratch folder per test.
fn dir(name: &str) -> common::Scratch {
    let d = common::scratch_dir(&format!("cli-run-{name}"));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Runs and parses the `--json` summary on stdout; the exit code must be 0.
fn run_json(args: &[&str]) -> (serde_json::Value, String) {
    let (code, out, err) = run(args);
    assert_eq!(code, 0, "{args:?}: {err}");
    let v: serde_json::Value = serde_json::from_str(out.trim())
        .unwrap_or_else(|e| panic!("{args:?}: stdout is not JSON ({e}): {out:?}"));
    (v, err)
}

/// ffprobe's width, height, frames read and frame rate of a video (common::ffprobe).
fn ffprobe(path: &Path) -> (u64, u64, u64, String) {
    let (w, h, n, rate, _) = common::ffprobe(path);
    (w, h, n, rate)
}

/// Records `frames` frames of the chart at 12.5 fps, 48x32, as fast as they render.
fn chart_clip(path: &Path, frames: &str) {
    let (code, _, err) = run(&[
        "record",
        "--source",
        "sim:chart",
        "--size",
        "48x32",
        "--fps",
        "12.5",
        "--bracket",
        "0.004,0.03",
        "--frames",
        frames,
        "--pace",
        "fast",
        "--out",
        s(path),
    ]);
    assert_eq!(code, 0, "{err}");
}

#[test]
fn a_clip_runs_to_y4m_that_ffprobe_reads_back() {
    let d = dir("y4m");
    let clip = d.join("chart.mcap");
    chart_clip(&clip, "12");
    // To a file, with a slow display: a clip is read at the pipeline's pace, nothing dropped.
    let y4m = d.join("out.y4m");
    let (v, err) = run_json(&[
        "run",
        "--source",
        &format!("clip:{}", s(&clip)),
        "--display",
        &format!("y4m:{}", s(&y4m)),
        "--frames",
        "100",
        "--sink-delay-ms",
        "15",
        "--json",
    ]);
    assert_eq!(ffprobe(&y4m), (48, 32, 12, "25/2".to_string()), "{err}");
    assert_eq!(v["captured"], 12);
    assert_eq!(v["processed"], 12);
    assert_eq!(v["dropped"], 0);
    assert_eq!(v["ended"], "end of stream");
    // To stdout, stopping at --frames before the clip's end.
    let out = mesopic()
        .args(["run", "--source", &format!("clip:{}", s(&clip))])
        .args(["--display", "y4m:-", "--frames", "5", "--chroma", "420jpeg"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let piped = d.join("piped.y4m");
    std::fs::write(&piped, &out.stdout).unwrap();
    assert_eq!(ffprobe(&piped), (48, 32, 5, "25/2".to_string()));
}

#[test]
fn a_slow_sink_drops_frames_and_keeps_latency_bounded() {
    // 40 fps for 2 s into a display that takes 50 ms a frame (at most 20 fps): about half
    // the frames must be dropped, and every frame shown must be recent.
    let common = [
        "run",
        "--source",
        "sim:chart",
        "--size",
        "48x32",
        "--fps",
        "40",
        "--bracket",
        "0.004",
        "--frames",
        "80",
        "--display",
        "none",
        "--json",
    ];
    let delay_ms = 50.0;
    let with = |extra: &[&str]| {
        let mut a: Vec<&str> = common.to_vec();
        a.extend_from_slice(extra);
        run_json(&a).0
    };
    let slow = with(&["--sink-delay-ms", "50"]);
    let (cap, done, drop) = (
        slow["captured"].as_u64().unwrap(),
        slow["processed"].as_u64().unwrap(),
        slow["dropped"].as_u64().unwrap(),
    );
    assert_eq!(cap, 80, "{slow}");
    assert_eq!(
        done + drop,
        cap,
        "every captured frame is shown or counted: {slow}"
    );
    // In 2 s at 50 ms a frame at most 40 + 1 frames are shown.
    assert!(drop >= 80 - 42, "{slow}");
    assert!(done >= 10, "the display still runs: {slow}");
    // Queue of 1: a frame waits at most for the one being shown, plus its own turn, plus a
    // capture interval; 3 frame times of the sink is generous, and far below the 2 s that an
    // unbounded queue would reach by the end.
    // Under an emulator (CI's aarch64 run under qemu-user) a frame of the pipeline takes tens
    // of milliseconds and the machine is shared, so the bound there is 1 s: still well below
    // the 3 s that 60 dropped frames of 50 ms would have queued without the bound.
    let emulated = std::env::var("MESOPIC_TEST_RUNNER").is_ok_and(|r| !r.trim().is_empty());
    let bound = if emulated {
        1000.0
    } else {
        3.0 * delay_ms + 60.0
    };
    let max = slow["latency"]["max_ms"].as_f64().unwrap();
    assert!(max < bound, "latency grew: {slow}");
    assert!(
        slow["latency"]["median_ms"].as_f64().unwrap() >= delay_ms,
        "the latency includes the display time: {slow}"
    );
    // A longer queue: more latency for the same display (it is the queue that bounds it: 6
    // queued frames are 150 ms of capture at 40 fps).
    let long = with(&["--sink-delay-ms", "50", "--queue", "6"]);
    let long_median = long["latency"]["median_ms"].as_f64().unwrap();
    let slow_median = slow["latency"]["median_ms"].as_f64().unwrap();
    assert!(
        long_median > slow_median + 60.0,
        "queue of 6: {long} vs {slow}"
    );
    assert_eq!(long["queue_slots"], 7);
    // No delay: the same source, nothing (or next to nothing, on a loaded machine) dropped.
    let fast = with(&[]);
    assert_eq!(fast["captured"], 80);
    assert!(fast["dropped"].as_u64().unwrap() <= 8, "{fast}");
}

#[test]
fn the_framebuffer_sink_on_a_file_holds_the_png_sinks_pixels() {
    let d = dir("fb");
    let args = |display: &str| {
        let (code, _, err) = run(&[
            "run",
            "--source",
            "sim:chart",
            "--size",
            "48x32",
            "--bracket",
            "0.004,0.03",
            "--frames",
            "2",
            "--pace",
            "fast",
            "--display",
            display,
        ]);
        assert_eq!(code, 0, "{display}: {err}");
    };
    let pngs = d.join("png");
    args(&format!("png:{}", s(&pngs)));
    // A 56x30 screen: 8 columns right of the frame stay black, 2 rows of it are cropped.
    let fb = d.join("fb.raw");
    args(&format!("fb:{}?format=xrgb8888&size=56x30", s(&fb)));
    let bytes = std::fs::read(&fb).unwrap();
    assert_eq!(bytes.len(), 56 * 30 * 4);
    let png = image::open(pngs.join("frame_000001.png"))
        .unwrap()
        .to_rgb8();
    let mut lit = 0;
    for y in 0..30 {
        for x in 0..56 {
            let p = &bytes[4 * (y * 56 + x)..4 * (y * 56 + x) + 4];
            if x < 48 {
                let q = png.get_pixel(x as u32, y as u32).0;
                // xrgb8888 little-endian: bytes B, G, R, X.
                assert_eq!([p[2], p[1], p[0]], q, "pixel {x},{y}");
                lit += usize::from(q != [0, 0, 0]);
            } else {
                assert_eq!(p, [0, 0, 0, 0], "pixel {x},{y} right of the frame");
            }
        }
    }
    assert!(lit > 100, "the chart is visible");
    // rgb565: the same frame in 16 bits, the top bits of each channel.
    let fb16 = d.join("fb16.raw");
    args(&format!("fb:{}?format=rgb565&size=48x32", s(&fb16)));
    let b16 = std::fs::read(&fb16).unwrap();
    let q = png.get_pixel(10, 20).0;
    let v = u16::from_le_bytes([b16[2 * (20 * 48 + 10)], b16[2 * (20 * 48 + 10) + 1]]);
    let want = (u16::from(q[0] >> 3) << 11) | (u16::from(q[1] >> 2) << 5) | u16::from(q[2] >> 3);
    assert_eq!(v, want);
}

#[test]
fn run_records_raw_processed_and_telemetry() {
    let d = dir("record");
    let clip = d.join("run.mcap");
    let (v, _) = run_json(&[
        "run",
        "--source",
        "sim:moonlight",
        "--size",
        "48x32",
        "--frames",
        "6",
        "--pace",
        "fast",
        "--display",
        "none",
        "--record",
        s(&clip),
        "--record-processed",
        "--record-telemetry",
        "--side-by-side",
        "--json",
    ]);
    assert_eq!(v["recorded"], 6);
    assert_eq!(v["width"], 96, "side by side");
    let (code, out, err) = run(&["inspect", s(&clip), "--json"]);
    assert_eq!(code, 0, "{err}");
    let i: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(i["frames"], 6);
    assert_eq!(i["width"], 48);
    assert_eq!(i["channels"]["/mesopic/raw"], 6);
    assert_eq!(i["channels"]["/mesopic/processed"], 6);
    assert_eq!(i["channels"]["/mesopic/telemetry"], 6);
    assert_eq!(i["metadata"]["generator"], "mesopic run");
    // Raw only unless asked.
    let raw_only = d.join("raw.mcap");
    run_json(&[
        "run",
        "--source",
        "sim:moonlight",
        "--size",
        "48x32",
        "--frames",
        "3",
        "--pace",
        "fast",
        "--display",
        "none",
        "--record",
        s(&raw_only),
        "--json",
    ]);
    let (_, out, _) = run(&["inspect", s(&raw_only), "--json"]);
    let i: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(i["channels"], serde_json::json!({"/mesopic/raw": 3}));
}

#[test]
fn every_sink_and_the_recorder_allocate_nothing_per_frame() {
    let d = dir("alloc");
    let png = d.join("png/");
    let y4m = d.join("o.y4m");
    let fb = format!("fb:{}?format=rgb565&size=96x64", s(&d.join("fb.raw")));
    for (k, display) in [
        "none".to_string(),
        format!("png:{}", s(&png)),
        format!("y4m:{}", s(&y4m)),
        fb,
    ]
    .iter()
    .enumerate()
    {
        let clip = d.join(format!("rec{k}.mcap"));
        let (v, err) = run_json(&[
            "run",
            "--source",
            "sim:chart",
            "--size",
            "96x64",
            "--bracket",
            "0.001,0.004,0.016",
            "--pace",
            "fast",
            "--threads",
            "1",
            "--frames",
            "150",
            "--display",
            display,
            "--record",
            s(&clip),
            "--record-processed",
            "--record-telemetry",
            "--json",
        ]);
        let per_frame = v["allocations_per_frame"]
            .as_f64()
            .unwrap_or_else(|| panic!("{display}: no allocations_per_frame: {v}"));
        // 140 frames after the warm-up: an allocation per frame anywhere (sink, recorder,
        // pipeline) would give at least 1. What remains is the once-a-second status line
        // (a few allocations each): at most a handful over the whole run.
        assert!(
            per_frame * 140.0 <= 8.0,
            "{display}: {per_frame} allocations per frame: {err}"
        );
    }
}

#[test]
fn sigint_stops_a_run_cleanly_and_finishes_its_recording() {
    let d = dir("sigint");
    let clip = d.join("live.mcap");
    let y4m = d.join("live.y4m");
    let child = mesopic()
        .args([
            "run",
            "--source",
            "sim:moonlight",
            "--size",
            "48x32",
            "--fps",
            "20",
        ])
        .args(["--frames", "100000", "--json", "--record", s(&clip)])
        .args([
            "--record-telemetry",
            "--display",
            &format!("y4m:{}", s(&y4m)),
        ])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_millis(1500));
    // SAFETY: signals our own child by its pid.
    assert_eq!(
        unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGINT) },
        0
    );
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["ended"], "SIGINT", "{v}");
    let (cap, done) = (
        v["captured"].as_u64().unwrap(),
        v["processed"].as_u64().unwrap(),
    );
    assert!(cap >= 5, "{v}");
    assert_eq!(done + v["dropped"].as_u64().unwrap(), cap, "{v}");
    // The recording holds every processed frame, and the Y4M stream every displayed one.
    let (code, o, e) = run(&["inspect", s(&clip), "--json"]);
    assert_eq!(code, 0, "{e}");
    let i: serde_json::Value = serde_json::from_str(&o).unwrap();
    assert_eq!(i["frames"], done, "{i}");
    assert_eq!(i["channels"]["/mesopic/telemetry"], done);
    assert_eq!(i["recovered_from_truncation"], false);
    assert_eq!(ffprobe(&y4m), (48, 32, done, "20/1".to_string()));
}

#[test]
fn a_config_file_sets_options_and_flags_override_it() {
    let d = dir("config");
    let pngs = d.join("pngs");
    let cfg = d.join("run.toml");
    std::fs::write(
        &cfg,
        format!(
            "# a live run of the chart\nsource = \"sim:chart\"\nsize = \"32x16\"\nframes = 3\n\
             fps = 25\nbracket = [0.004, 0.03]\npace = \"fast\"\ndisplay = \"png:{}\"\n\
             side_by_side = true\n",
            s(&pngs)
        ),
    )
    .unwrap();
    let (v, _) = run_json(&["run", "--config", s(&cfg), "--json"]);
    assert_eq!(v["captured"], 3);
    assert_eq!(v["source"], "sim:chart");
    let img = image::open(pngs.join("frame_000002.png")).unwrap();
    assert_eq!(
        (img.width(), img.height()),
        (64, 16),
        "side by side from the file"
    );
    // Flags win: 2 frames to another display.
    let (v, _) = run_json(&[
        "run",
        "--config",
        s(&cfg),
        "--frames",
        "2",
        "--display",
        "none",
        "--json",
    ]);
    assert_eq!(v["captured"], 2);
    assert_eq!(v["displayed"], 2);
    assert!(!pngs.join("frame_000003.png").exists());
}

#[test]
fn bad_input_exits_2_naming_the_problem() {
    let d = dir("bad");
    let write = |name: &str, text: &str| {
        let p = d.join(name);
        std::fs::write(&p, text).unwrap();
        p
    };
    let unknown = write("unknown.toml", "source = \"sim:chart\"\nframs = 3\n");
    let wrong = write("wrong.toml", "frames = \"ten\"\n");
    let scheme = write("scheme.toml", "source = \"rtsp://cam\"\n");
    let zero = write("zero.toml", "frames = 0\n");
    let cases: Vec<(Vec<String>, Vec<&str>)> = vec![
        (
            vec!["--config".into(), s(&unknown).into()],
            vec!["unknown.toml", "unknown key `frams`"],
        ),
        (
            vec!["--config".into(), s(&wrong).into()],
            vec!["wrong.toml", "key `frames`", "expected an integer"],
        ),
        (
            vec!["--config".into(), s(&scheme).into()],
            vec!["scheme.toml", "key `source`", "unknown source scheme"],
        ),
        (
            vec!["--config".into(), s(&zero).into()],
            vec!["zero.toml", "key `frames`"],
        ),
        (
            vec!["--config".into(), s(&d.join("missing.toml")).into()],
            vec!["missing.toml", "cannot read"],
        ),
        (
            vec!["--source".into(), "rtsp://cam".into()],
            vec!["unknown source scheme"],
        ),
        (vec!["--frames".into(), "0".into()], vec!["--frames"]),
        (
            vec![
                "--source".into(),
                "sim:chart".into(),
                "--bracket".into(),
                "0.01,0".into(),
            ],
            vec!["--bracket", "positive"],
        ),
        (
            vec!["--display".into(), "fb:x?format=yuv&size=2x2".into()],
            vec!["--display", "format=yuv"],
        ),
        (
            vec!["--display".into(), format!("fb:{}", s(&zero))],
            vec!["zero.toml", "not a framebuffer device"],
        ),
        (vec!["--queue".into(), "0".into()], vec!["--queue"]),
    ];
    for (rest, needles) in cases {
        let mut a: Vec<&str> = vec!["run", "--size", "32x16"];
        a.extend(rest.iter().map(String::as_str));
        let (code, _, err) = run(&a);
        assert_eq!(code, 2, "{a:?}: {err}");
        assert_eq!(err.lines().count(), 1, "{a:?}: one line expected: {err}");
        for n in needles {
            assert!(err.contains(n), "{a:?}: {err:?} should mention {n:?}");
        }
    }
}
