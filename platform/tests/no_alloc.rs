//! The per-frame paths allocate nothing in steady state: the virtual camera's `next_frame`
//! (rendering, noise, walkers, auto bracket) and the clip reader's `next_raw`. A counting global
//! allocator counts every allocation made while frames are produced.

use mesopic_pipeline::alloc_count::{allocations, thread_allocations, CountingAllocator};
use mesopic_platform::recording::{ClipReader, ClipWriter, RecordingOptions};
use mesopic_platform::virtual_camera::scenario::Scenario;
use mesopic_platform::virtual_camera::{VirtualCamera, VirtualCameraConfig};
use mesopic_platform::{FrameSource, RawFrameBuf};

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

#[test]
fn camera_and_reader_allocate_nothing_per_frame() {
    // Single-threaded rayon: the count is then ours alone (worker threads of a pool started
    // elsewhere in this binary could allocate for their own reasons).
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let mut cfg = VirtualCameraConfig::new(Scenario::Moonlight);
    cfg.width = 128;
    cfg.height = 72;
    let mut cam = VirtualCamera::new(cfg).unwrap();
    let mut buf = RawFrameBuf::new(cam.format());
    let per_frame = pool.install(|| {
        for _ in 0..4 {
            cam.next_frame(&mut buf).unwrap();
        }
        // Counted on every thread (the pool's workers render), so an allocation by the test
        // harness's own threads would count too: take the least of three runs. An allocation
        // of the camera's shows in every run; the harness's are rare and random.
        (0..3)
            .map(|_| {
                let before = allocations();
                for _ in 0..20 {
                    cam.next_frame(&mut buf).unwrap();
                }
                (allocations() - before) as f64 / 20.0
            })
            .fold(f64::INFINITY, f64::min)
    });
    assert_eq!(per_frame, 0.0, "virtual camera allocations per frame");

    let d = std::env::temp_dir().join(format!("mesopic-noalloc-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    let path = d.join("a.mcap");
    let mut w = ClipWriter::create(&path, cam.format(), &RecordingOptions::default()).unwrap();
    for _ in 0..30 {
        let info = cam.next_frame(&mut buf).unwrap();
        w.write_raw(&buf, &info).unwrap();
    }
    w.finish().unwrap();
    let mut r = ClipReader::open(&path).unwrap();
    for _ in 0..5 {
        r.next_raw(&mut buf).unwrap().unwrap();
    }
    // The reader runs on this thread alone: count this thread only.
    let before = thread_allocations();
    for _ in 0..20 {
        r.next_raw(&mut buf).unwrap().unwrap();
    }
    let reads = thread_allocations() - before;
    assert_eq!(reads, 0, "clip reader allocations over 20 frames");
}
