//! The per-frame paths allocate nothing in steady state: the virtual camera's `next_frame`
//! (rendering, noise, walkers, auto bracket), the clip reader's `next_raw`, and the clip
//! writer's `write_raw`, `write_processed` and `write_telemetry` (chunks closing during the
//! count; past 1024 chunks only the summary's chunk-index list grows, by doubling). A counting
//! global allocator counts every allocation made while frames are produced.

use mesopic_pipeline::alloc_count::{allocations, thread_allocations, CountingAllocator};
use mesopic_pipeline::FrameMeta;
use mesopic_platform::recording::{ClipReader, ClipWriter, RecordingOptions, Telemetry};
use mesopic_platform::virtual_camera::scenario::Scenario;
use mesopic_platform::virtual_camera::{VirtualCamera, VirtualCameraConfig};
use mesopic_platform::{FrameInfo, FrameSource, RawFrameBuf};

// The shared scratch folders of the tests (one per test, removed when it passes).
#[path = "../../tests/src/scratch.rs"]
mod scratch;
use scratch::scratch_dir;

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

/// One test at a time: the camera's count is over every thread, so another test allocating
/// in parallel (the harness runs them on several threads) would show up in it.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

#[test]
fn camera_and_reader_allocate_nothing_per_frame() {
    let _serial = serial();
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

    let d = scratch_dir("noalloc");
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

#[test]
fn the_clip_writer_allocates_nothing_per_frame_with_chunks_closing() {
    let _serial = serial();
    // Raw, processed and telemetry on every frame, a chunk closed every 10 frames: 100 counted
    // frames close 10 chunks (their message indexes, chunk indexes and statistics included).
    let f = mesopic_platform::FrameFormat {
        width: 160,
        height: 90,
        bit_depth: 12,
        black_level: 64,
        white_level: 4095,
        cfa: Default::default(),
    };
    let mut buf = RawFrameBuf::new(f);
    for (i, v) in buf.data_mut().iter_mut().enumerate() {
        *v = (i * 37 % 4096) as u16;
    }
    let rgb: Vec<u8> = (0..3 * 80 * 45).map(|i| (i % 251) as u8).collect();
    let d = scratch_dir("noalloc-w");
    let path = d.join("w.mcap");
    let opts = RecordingOptions {
        flush_every_frames: 10,
        processed: Some((80, 45)),
        telemetry: true,
        ..RecordingOptions::default()
    };
    let mut w = ClipWriter::create(&path, f, &opts).unwrap();
    let write = |w: &mut ClipWriter, seq: u64| {
        let info = FrameInfo {
            meta: FrameMeta {
                sequence: seq,
                timestamp_ns: 1_000_000 + seq * 33_333_333,
                exposure_s: 0.001 * (1 + seq % 3) as f64,
                analogue_gain: 1.0,
            },
            bracket_index: (seq % 3) as u8,
            bracket_count: 3,
        };
        w.write_raw(&buf, &info).unwrap();
        w.write_processed(&rgb, info.meta.timestamp_ns).unwrap();
        let mut t = Telemetry {
            timestamp_ns: info.meta.timestamp_ns,
            sequence: seq,
            l_cones: 0.5 + seq as f64,
            l_rods: 1e-3,
            ..Telemetry::default()
        };
        t.stages[0] = ("demosaic", 1.25);
        t.stages[1] = ("render", 7.5);
        t.n_stages = 2;
        w.write_telemetry(&t).unwrap();
    };
    // Warm-up: the first chunks (and the OS's first pages of the file).
    for seq in 0..25 {
        write(&mut w, seq);
    }
    let durable_before = w.durable_frames();
    // The writer runs on this thread alone: count this thread only.
    let before = thread_allocations();
    for seq in 25..125 {
        write(&mut w, seq);
    }
    let writes = thread_allocations() - before;
    let closed = w.durable_frames() - durable_before;
    assert_eq!(closed, 100, "ten chunks closed during the count");
    assert_eq!(
        writes, 0,
        "clip writer allocations over 100 frames (raw, processed, telemetry)"
    );
    assert_eq!(w.finish().unwrap(), 125);
    let rep = mesopic_platform::recording::inspect(&path).unwrap();
    assert_eq!(rep.frames, 125);
    assert_eq!(rep.channels["/mesopic/telemetry"], 125);
    assert_eq!(rep.channels["/mesopic/processed"], 125);
}

#[test]
fn thousands_of_chunk_closes_allocate_only_the_chunk_index_doublings() {
    let _serial = serial();
    // One frame a chunk, 3000 chunks: the summary's chunk-index list is reserved for 1024 and
    // doubles (to 2048, then 4096): 2 allocations in all, none per frame or per chunk.
    let f = mesopic_platform::FrameFormat {
        width: 16,
        height: 8,
        bit_depth: 12,
        black_level: 64,
        white_level: 4095,
        cfa: Default::default(),
    };
    let mut buf = RawFrameBuf::new(f);
    buf.data_mut().fill(500);
    let d = scratch_dir("noalloc-c");
    let path = d.join("c.mcap");
    let opts = RecordingOptions {
        flush_every_frames: 1,
        ..RecordingOptions::default()
    };
    let mut w = ClipWriter::create(&path, f, &opts).unwrap();
    let info = |seq: u64| FrameInfo {
        meta: FrameMeta {
            sequence: seq,
            timestamp_ns: seq * 1000,
            exposure_s: 0.01,
            analogue_gain: 1.0,
        },
        bracket_index: 0,
        bracket_count: 1,
    };
    w.write_raw(&buf, &info(0)).unwrap();
    let before = thread_allocations();
    for seq in 1..3000 {
        w.write_raw(&buf, &info(seq)).unwrap();
    }
    let allocs = thread_allocations() - before;
    assert_eq!(w.durable_frames(), 3000, "a chunk closed per frame");
    assert_eq!(allocs, 2, "allocations over 2999 chunk closes");
    w.finish().unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    assert_eq!(summary.chunk_indexes.len(), 3000);
}
