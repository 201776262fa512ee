//! Proves the demosaic stage allocates nothing per frame at the paper camera's size (1320 x
//! 736): a counting global allocator around the system one, every method and denoiser with
//! `threads = 1`, one warm-up frame, then exactly zero allocations over 20 `process` calls.
//! With `threads = 2` (a rayon pool) allocations per frame are measured (over 5 calls) and
//! printed only.
//!
//! The serial case counts the test's own thread only (`thread_allocations`), so the test
//! harness's threads cannot disturb it; nothing is printed while counting (printing allocates).

use mesopic_pipeline::alloc_count::{allocations, thread_allocations, CountingAllocator};
use mesopic_pipeline::demosaic::{DemosaicConfig, Demosaicer, Denoise, Method};
use mesopic_pipeline::{CfaTile, MosaicView, Rgbp};
use mesopic_tests::scenes::{
    mosaic, resolution_chart, BIT_DEPTH, BLACK, CHART_HEIGHT, CHART_WIDTH, WHITE,
};

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

/// Frames counted after the warm-up with one thread (asserted zero): the task's 20.
const FRAMES: usize = 20;
/// Frames counted with two threads (printed only, a per-frame figure): 5 give it to 0.2 of an
/// allocation, and cost a quarter of 20 under qemu-user in CI (this test was the slowest there).
const POOLED_FRAMES: usize = 5;

/// Allocations over [`FRAMES`] (one thread) or [`POOLED_FRAMES`] `process` calls after one
/// warm-up frame.
fn allocations_over_frames(raw: &[u16], method: Method, denoise: Denoise, threads: usize) -> usize {
    let frames = if threads == 1 { FRAMES } else { POOLED_FRAMES };
    let (w, h) = (CHART_WIDTH, CHART_HEIGHT);
    let view = MosaicView::new(raw, w, h, w, BIT_DEPTH, BLACK, WHITE).unwrap();
    let cfg = DemosaicConfig {
        method,
        denoise,
        threads,
        ..Default::default()
    };
    let mut d = Demosaicer::new(w, h, CfaTile::default(), cfg).unwrap();
    let mut out = Rgbp::new(w, h);
    d.process(&view, &mut out).unwrap();
    // One thread: count this thread only (the test harness's threads may allocate meanwhile);
    // more: every thread, since rayon's workers do the work.
    let count = if threads == 1 {
        thread_allocations
    } else {
        allocations
    };
    let before = count();
    for _ in 0..frames {
        d.process(&view, &mut out).unwrap();
    }
    let n = (count() - before) as usize;
    // The output is used, so the frames cannot be optimised away; and the chart is not black.
    assert!(out.planes[3].data().iter().any(|&v| v > 0));
    n
}

#[test]
fn process_allocates_nothing_per_frame_with_one_thread() {
    let raw = mosaic(&resolution_chart(), &CfaTile::default(), BLACK, WHITE);
    let mut serial = Vec::new();
    let mut pooled = Vec::new();
    for method in [Method::Paper, Method::Bilinear] {
        for denoise in [Denoise::Impulse, Denoise::Median7, Denoise::None] {
            serial.push((
                method,
                denoise,
                allocations_over_frames(&raw, method, denoise, 1),
            ));
            pooled.push((
                method,
                denoise,
                allocations_over_frames(&raw, method, denoise, 2),
            ));
        }
    }
    for &(method, denoise, n) in &serial {
        println!("threads 1, {method:?} {denoise:?}: {n} allocations in {FRAMES} frames");
    }
    for &(method, denoise, n) in &pooled {
        println!(
            "threads 2, {method:?} {denoise:?}: {n} allocations in {POOLED_FRAMES} frames ({:.1} per frame)",
            n as f64 / POOLED_FRAMES as f64
        );
    }
    for &(method, denoise, n) in &serial {
        assert_eq!(
            n, 0,
            "{method:?} {denoise:?} with threads = 1 allocated {n} times in {FRAMES} frames"
        );
    }
}
