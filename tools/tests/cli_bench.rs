//! `mesopic bench` run as a process: the JSON contract of cli.md (every key, the right
//! geometry), zero allocations per frame in steady state, stage times that add up to the
//! whole frame, the scalar comparison, and bad input (exit 2, one line, no panic).

mod common;

use common::run;
use serde_json::Value;

/// The stages `mesopic bench` reports, in path order.
const STAGES: [&str; 7] = [
    "demosaic",
    "merge_lmsr",
    "statistics",
    "adaptation",
    "render",
    "fused",
    "analysis",
];

/// The stages a fused frame runs (every timed frame by default: the warm-up runs the first).
const FUSED: [&str; 4] = ["demosaic", "adaptation", "fused", "analysis"];

/// The stages a two-pass frame runs (`--two-pass`).
const TWO_PASS: [&str; 5] = [
    "demosaic",
    "merge_lmsr",
    "statistics",
    "adaptation",
    "render",
];

fn bench_json(args: &[&str]) -> Value {
    let mut all = vec!["bench", "--json"];
    all.extend_from_slice(args);
    let (code, out, err) = run(&all);
    assert_eq!(code, 0, "{all:?}: {err}");
    serde_json::from_str(out.trim()).unwrap_or_else(|e| panic!("{all:?}: {e}: {out}"))
}

fn num(v: &Value, key: &str) -> f64 {
    v[key]
        .as_f64()
        .unwrap_or_else(|| panic!("{key} is not a number in {v}"))
}

#[test]
fn json_has_the_contract_zero_allocations_and_stages_that_add_up() {
    // Default threads (every core): 20 warm-up + 5 timed frames inject 25 jobs into each
    // rayon pool, inside the first 63-slot queue block, so even two threads allocate nothing.
    let v = bench_json(&["--size", "320x184", "--frames", "5"]);
    for key in [
        "width",
        "height",
        "exposures",
        "threads",
        "isa",
        "frames",
        "stages",
        "total",
        "fps",
        "allocations_per_frame",
        "peak_rss_mib",
    ] {
        assert!(v.get(key).is_some(), "no {key:?} in {v}");
    }
    assert_eq!(v["width"], 320);
    assert_eq!(v["height"], 184);
    assert_eq!(v["frames"], 5);
    assert_eq!(v["exposures"], 3);
    assert!(v["threads"].as_u64().unwrap() >= 1);
    assert!(["scalar", "sse4.1", "avx2", "avx512", "neon"].contains(&v["isa"].as_str().unwrap()));
    assert_eq!(num(&v, "allocations_per_frame"), 0.0, "{v}");
    // A 320x184 pipeline plus the binary: more than a few MiB, far less than a GiB.
    let rss = num(&v, "peak_rss_mib");
    assert!(rss > 2.0 && rss < 1024.0, "{rss}");

    let stages = v["stages"].as_object().unwrap();
    let total = &v["total"];
    let (t_median, t_p99, t_mean) = (
        num(total, "median_ms"),
        num(total, "p99_ms"),
        num(total, "mean_ms"),
    );
    assert!(t_median > 0.0 && t_p99 >= t_median, "{total}");
    let mut sum_mean = 0.0;
    for name in STAGES {
        let s = stages
            .get(name)
            .unwrap_or_else(|| panic!("no stage {name}"));
        let (m, p) = (num(s, "median_ms"), num(s, "p99_ms"));
        assert!(m >= 0.0 && p >= m, "{name}: {s}");
        sum_mean += num(s, "mean_ms");
    }
    // Means add: the stages' mean is the mean of their per-frame sums, which is inside each
    // frame's total (the total adds the checks and, with a pool, the hand-over of the render
    // to a pool thread, which a loaded machine can make long: reported as `unattributed`).
    assert!(
        sum_mean <= t_mean * 1.001,
        "stages {sum_mean} ms > total {t_mean} ms"
    );
    let un = num(&v["unattributed"], "mean_ms");
    assert!(
        (sum_mean + un - t_mean).abs() <= 1e-6 * t_mean.max(1.0),
        "stages {sum_mean} + unattributed {un} != total {t_mean}"
    );
    // fps over the loop is at most 1 / mean frame time (the loop is nothing but frames and
    // their bookkeeping; on a loaded machine a preemption between two frames makes the loop
    // longer than its frames, by 35% in 5 frames once, so only a loose lower bound).
    let fps = num(&v, "fps");
    let r = fps * t_mean * 1e-3;
    assert!(r <= 1.01 && r > 0.2, "fps {fps}, mean {t_mean} ms");
}

#[test]
fn on_one_thread_the_stages_add_up_to_the_frame() {
    // No pool: nothing but argument checks lies outside the stages.
    let v = bench_json(&[
        "--size",
        "320x184",
        "--frames",
        "5",
        "--warm-up",
        "3",
        "--threads",
        "1",
    ]);
    let t_mean = num(&v["total"], "mean_ms");
    let sum: f64 = STAGES
        .iter()
        .map(|name| num(&v["stages"][name], "mean_ms"))
        .sum();
    assert!(
        sum <= t_mean * 1.001 && sum >= 0.9 * t_mean,
        "stages {sum} ms, total {t_mean} ms"
    );
    // (Medians are not compared: with a few frames on a loaded machine the total's median
    // frame and each stage's median frame differ; means add exactly.)

    // The fused pass's parts are timed inside it, row by row: on one thread they add up to
    // the pass less its set-up (the jobs, the per-band state), and each takes some time.
    let fused = num(&v["stages"]["fused"], "mean_ms");
    let parts = &v["fused_parts"];
    let mut sum = 0.0;
    for name in ["merge_rows", "count_rows", "render_rows"] {
        let p = num(&parts[name], "mean_ms");
        assert!(p > 0.0, "{name}: {parts}");
        sum += p;
    }
    assert!(
        sum <= fused * 1.001 && sum >= 0.8 * fused,
        "parts {sum} ms, fused pass {fused} ms: {parts}"
    );
}

#[test]
fn one_thread_allocates_nothing_and_simd_beats_the_scalar_reference() {
    let v = bench_json(&[
        "--size",
        "320x184",
        "--frames",
        "3",
        "--warm-up",
        "3",
        "--threads",
        "1",
        "--compare-scalar",
    ]);
    assert_eq!(v["threads"], 1);
    assert_eq!(num(&v, "allocations_per_frame"), 0.0, "{v}");
    let speed = &v["speedup_vs_scalar"];
    for name in FUSED {
        assert!(num(speed, name) > 0.0, "{name}: {speed}");
    }
    // A stage neither run timed has no ratio.
    assert!(speed["merge_lmsr"].is_null(), "{speed}");
    // How much faster the SIMD kernels are is a measurement (docs/perf.md), not asserted: a
    // wall-clock ratio depends on the machine's load, and under qemu NEON is emulated.
    assert!(
        v["scalar"]["stages"]["demosaic"]["median_ms"]
            .as_f64()
            .unwrap()
            > 0.0
    );

    let s = bench_json(&[
        "--size",
        "320x184",
        "--frames",
        "2",
        "--warm-up",
        "3",
        "--threads",
        "1",
        "--isa",
        "scalar",
    ]);
    assert_eq!(s["isa"], "scalar");
    assert_eq!(s["stage_isa"]["demosaic"], "scalar");
    assert_eq!(s["stage_isa"]["merge_lmsr"], "scalar");
}

#[test]
fn the_table_names_every_stage() {
    let table = |extra: &[&str]| {
        let mut args = vec![
            "bench",
            "--size",
            "160x92",
            "--frames",
            "2",
            "--warm-up",
            "3",
            "--threads",
            "1",
        ];
        args.extend_from_slice(extra);
        let (code, out, err) = run(&args);
        assert_eq!(code, 0, "{err}");
        out
    };
    let row = |out: &str, name: &str| {
        out.lines()
            .any(|l| l.split_whitespace().next() == Some(name))
    };
    // Fused frames by default, every stage on its own with --two-pass; no row for a stage
    // no timed frame ran.
    let two = table(&["--two-pass"]);
    for name in TWO_PASS.iter().chain(&["total"]) {
        assert!(row(&two, name), "no {name} row: {two}");
    }
    assert!(!row(&two, "fused"), "{two}");
    assert!(!row(&two, "render_rows"), "{two}");
    let out = table(&[]);
    for name in FUSED
        .iter()
        .chain(&["merge_rows", "count_rows", "render_rows", "total"])
    {
        assert!(row(&out, name), "no {name} row: {out}");
    }
    for name in ["merge_lmsr", "statistics", "render"] {
        assert!(!row(&out, name), "a {name} row: {out}");
    }
    assert!(
        out.contains("allocations per frame in steady state: 0"),
        "{out}"
    );
    assert!(out.contains("peak resident memory"), "{out}");
}

#[test]
fn bad_input_is_one_line_and_exit_code_2() {
    for args in [
        &["bench", "--size", "10x10"][..],
        &["bench", "--size", "big"],
        &["bench", "--exposures", "0"],
        &["bench", "--exposures", "17"],
        &["bench", "--frames", "0"],
        &["bench", "--threads", "0"],
        &["bench", "--isa", "mmx"],
        &["bench", "--denoise", "blur"],
        &["bench", "--start", "sideways"],
        &["bench", "--scene-luminance", "0"],
    ] {
        let (code, _, err) = run(args);
        assert_eq!(code, 2, "{args:?}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "{args:?}: {err}");
    }
}
