//! Proves the whole frame allocates nothing in steady state, on one thread and on two: a
//! counting global allocator around the system one, and 100 frames of `Pipeline::process`
//! (demosaic of the incoming exposure, window, HDR merge + LMSR, goal histograms, adaptation
//! step, both renderings, Durand tone mapping, kappa, RGB8) at 1320x736 with a cycling
//! 3-exposure bracket, after a warm-up.
//!
//! The counter is [`allocations`]: every thread, so the rayon workers of the pipeline's and
//! the demosaicer's pools count too. The binary has no test harness (`harness = false` in
//! Cargo.toml): the harness's own threads allocate (its "running for over 60 seconds"
//! notice did, inside the counted window). Nothing is printed while counting.
//!
//! One thread: exactly 0 allocations. Two threads, with the frame loop inside
//! `Pipeline::install` (on a pool thread, as `mesopic bench` runs it): exactly 0 too. Two
//! threads with the loop on an outside thread: each `Pipeline::process` enters the pipeline's
//! one pool once, which injects a job into its global queue (`Registry::inject` ->
//! crossbeam-deque `Injector::push`), and that queue is a linked list of 63-slot blocks: every
//! 63rd injected job allocates a new block (~1 KiB; the old one is freed). So that run asserts
//! that every allocation is such a block (by its backtrace) and that there are at most one per
//! 63 frames (plus one for the block boundary); any other allocation fails.
//!
//! The global allocator is the project's [`CountingAllocator`] with a tracer around it: while
//! armed, each counted allocation also records its backtrace (the tracer's own allocations go
//! straight to the system allocator, uncounted), so a failure says where the allocation was.

#[path = "../benches/frame_scene/mod.rs"]
mod frame_scene;

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;

use frame_scene::Scene;
use mesopic_pipeline::alloc_count::{allocations, CountingAllocator};

/// Backtraces kept per run: enough to attribute every allocation of a run that is near the
/// bound (a dozen), so a run with more is unattributed by construction.
const MAX_TRACES: usize = 64;

static ARMED: AtomicBool = AtomicBool::new(false);
static TRACES: Mutex<Vec<String>> = Mutex::new(Vec::new());

thread_local! {
    // `const` and no destructor: safe to read inside the allocator.
    static IN_TRACE: Cell<bool> = const { Cell::new(false) };
}

/// [`CountingAllocator`] plus, while [`ARMED`], a backtrace of every counted allocation.
struct Traced;

impl Traced {
    /// Whether this allocation is the tracer's own (then it bypasses the counter).
    fn own(&self) -> bool {
        IN_TRACE.try_with(|t| t.get()).unwrap_or(true)
    }

    fn record(&self) {
        if !ARMED.load(Ordering::Relaxed) {
            return;
        }
        let _ = IN_TRACE.try_with(|t| t.set(true));
        let bt = std::backtrace::Backtrace::force_capture().to_string();
        if let Ok(mut v) = TRACES.lock() {
            if v.len() < MAX_TRACES {
                v.push(bt);
            }
        }
        let _ = IN_TRACE.try_with(|t| t.set(false));
    }
}

// SAFETY: every method forwards to `CountingAllocator` (itself forwarding to `System`) or, for
// the tracer's own allocations, to `System`, with the caller's arguments unchanged; a block is
// freed by the allocator family that made it (`CountingAllocator` frees through `System`).
unsafe impl GlobalAlloc for Traced {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if self.own() {
            return unsafe { System.alloc(layout) };
        }
        self.record();
        unsafe { CountingAllocator.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if self.own() {
            return unsafe { System.alloc_zeroed(layout) };
        }
        self.record();
        unsafe { CountingAllocator.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if self.own() {
            return unsafe { System.realloc(ptr, layout, new_size) };
        }
        self.record();
        unsafe { CountingAllocator.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static ALLOCATOR: Traced = Traced;

/// Takes the backtraces recorded so far.
fn take_traces() -> Vec<String> {
    TRACES
        .lock()
        .map(|mut v| std::mem::take(&mut *v))
        .unwrap_or_default()
}

/// Whether a backtrace is a rayon global-queue block: `Registry::inject` allocating in
/// crossbeam-deque's `Injector::push`.
fn is_injector_block(bt: &str) -> bool {
    let frames: Vec<&str> = bt
        .lines()
        .map(str::trim)
        .filter(|l| !l.starts_with("at "))
        .collect();
    let inject = frames.iter().any(|l| l.ends_with(": inject"));
    let push = frames
        .iter()
        .any(|l| l.contains(": push<rayon_core::job::JobRef>"));
    let path = bt.contains("crossbeam-deque");
    inject && push && path
}

/// Backtraces cut to the frames of this workspace and rayon's queues (or whole with
/// `ALLOC_TRACE_ALL`).
fn show(traces: &[String]) -> String {
    traces
        .iter()
        .map(|bt| {
            bt.lines()
                .filter(|l| {
                    let l = l.trim_start();
                    std::env::var_os("ALLOC_TRACE_ALL").is_some()
                        || !l.starts_with("at ")
                            && ["mesopic", "rayon", "crossbeam"]
                                .iter()
                                .any(|k| l.contains(k))
                })
                .collect::<Vec<_>>()
                .join("\n")
        })
        .collect::<Vec<_>>()
        .join("\n----\n")
}

/// Frames counted after the warm-up: the 100.
const FRAMES: u64 = 100;
/// Warm-up frames: fill the 3-exposure window, start the pools' threads, let rayon's queues
/// and deques reach their steady size.
const WARM_UP: u64 = 20;
/// Jobs the pipeline injects into its pool per frame at 2 threads, called from outside the
/// pool: one `install` (both halves of `Pipeline::process`).
const INJECTED_PER_FRAME: u64 = 1;
/// Pools injected into (each has its own 63-slot block sequence): the pipeline's one.
const POOLS: u64 = 1;
/// Jobs per crossbeam-deque `Injector` block (its `BLOCK_CAP`, `LAP - 1` = 63).
const INJECTOR_BLOCK_JOBS: u64 = 63;

/// One counted run: allocations over [`FRAMES`] frames after the warm-up, their backtraces,
/// and the last frame's mean kappa.
struct Count {
    allocations: u64,
    traces: Vec<String>,
    kappa: f64,
}

/// Counts [`FRAMES`] frames after the warm-up; `inside` runs the whole loop inside
/// `Pipeline::install`.
fn allocations_over_frames(scene: &Scene, threads: usize, inside: bool) -> Count {
    let mut p = scene.pipeline(threads);
    let mut out = vec![0u8; 3 * scene.width * scene.height];
    let frames = |p: &mut mesopic_pipeline::pipeline::Pipeline, out: &mut [u8]| {
        let mut kappa = 0.0;
        for i in 0..WARM_UP {
            p.process(&scene.view(i), &scene.meta(i), out).unwrap();
        }
        let _ = take_traces();
        ARMED.store(true, Ordering::Relaxed);
        let before = allocations();
        for i in WARM_UP..WARM_UP + FRAMES {
            kappa = p
                .process(&scene.view(i), &scene.meta(i), out)
                .unwrap()
                .kappa_mean;
        }
        let n = allocations() - before;
        ARMED.store(false, Ordering::Relaxed);
        (n, kappa)
    };
    let (n, kappa) = if inside {
        p.install(|p| frames(p, &mut out))
    } else {
        frames(&mut p, &mut out)
    };
    // The output is used (and not black), so the frames cannot be optimised away.
    assert!(out.iter().any(|&v| v > 0));
    Count {
        allocations: n,
        traces: take_traces(),
        kappa,
    }
}

fn main() {
    // Under an emulator (CI's aarch64 run sets MESOPIC_TEST_RUNNER to qemu-user) 240 whole
    // 1320x736 frames take a quarter of an hour; a quarter of the size has the same buffers,
    // bands and pools, so the same allocations.
    let emulated = std::env::var("MESOPIC_TEST_RUNNER").is_ok_and(|r| !r.trim().is_empty());
    let (w, h) = if emulated { (320, 184) } else { (1320, 736) };
    let scene = Scene::new(w, h, 3);
    let one = allocations_over_frames(&scene, 1, false);
    let inside = allocations_over_frames(&scene, 2, true);
    let two = allocations_over_frames(&scene, 2, false);
    for (what, c) in [
        ("threads 1", &one),
        ("threads 2, loop inside install", &inside),
        ("threads 2, loop outside", &two),
    ] {
        println!(
            "alloc_frame: {what}: {} allocations in {FRAMES} frames after {WARM_UP} \
             warm-up, kappa {:.3}",
            c.allocations, c.kappa
        );
        // The viewer is still adapting from daylight: the second rendering really ran.
        assert!(c.kappa < 0.999, "{what}: kappa {}", c.kappa);
    }
    for (what, c) in [
        ("threads 1", &one),
        ("threads 2, loop inside install", &inside),
    ] {
        assert_eq!(
            c.allocations,
            0,
            "{what}: {} allocations in {FRAMES} whole frames after warm-up; where:\n{}",
            c.allocations,
            show(&c.traces)
        );
    }
    let blocks = two.traces.iter().filter(|t| is_injector_block(t)).count() as u64;
    let others = two.allocations - blocks.min(two.allocations);
    println!(
        "alloc_frame: threads 2, loop outside: {blocks} of {} are rayon Injector blocks \
         (Registry::inject -> crossbeam-deque Injector::push), {others} other",
        two.allocations
    );
    assert_eq!(
        others,
        0,
        "threads 2: {others} allocations that are not rayon's injector blocks; where:\n{}",
        show(&two.traces)
    );
    let bound = (FRAMES * INJECTED_PER_FRAME).div_ceil(INJECTOR_BLOCK_JOBS) + POOLS;
    assert!(
        blocks <= bound,
        "threads 2: {blocks} injector blocks in {FRAMES} frames, more than one per \
         {INJECTOR_BLOCK_JOBS} injected jobs ({bound}): the pipeline injects more jobs than \
         its {INJECTED_PER_FRAME} install a frame"
    );
    println!("alloc_frame: ok");
}
