//! Throughput and allocations of the clip writer against the old one (the `mcap` crate's
//! `Writer`, `support/old_writer.rs`) on full-size 1320x736 raw frames written into the temp
//! folder (ignored by default: it writes about 7 GB, in turns of at most 0.7 GB, each file
//! removed after its turn). Run with
//! `cargo test --release -p mesopic-platform --test writer_speed -- --ignored --nocapture`.
//!
//! `MESOPIC_SPEED_DIR=/dev/shm` writes into a tmpfs instead, which leaves out the disk's
//! writeback throttling (on a loaded machine it stalls whole runs at random);
//! `MESOPIC_SPEED_ONLY=new` (or `old`) runs one writer alone, for a profiler.
//!
//! The two writers take turns (three runs each), so both see the same machine load. Printed per
//! run: frames per second (wall clock over the run), the least and median time of one frame's
//! writes, this thread's CPU time per frame (`/proc/thread-self/schedstat`: user and kernel,
//! the page cache copy included, and split by `/proc/thread-self/stat`) and the allocations
//! per frame after a warm-up.

#[path = "support/old_writer.rs"]
mod old_writer;

use mesopic_pipeline::alloc_count::{thread_allocations, CountingAllocator};
use mesopic_pipeline::{CfaTile, FrameMeta};
use mesopic_platform::recording::{ClipWriter, RecordingOptions, Telemetry};
use mesopic_platform::{FrameFormat, FrameInfo, RawFrameBuf};
use old_writer::OldWriter;
use std::time::Instant;

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

/// Frames timed per run of raw frames: 200 full frames are about 390 MB.
const FRAMES: u64 = 200;

/// Frames timed per run with processed frames and telemetry too (5.9 MB a frame: the
/// processed frame is base64 in JSON).
const FRAMES_WITH_PROCESSED: u64 = 100;

/// Frames written before timing (the first chunks, the page cache's first pages).
const WARM_UP: u64 = 20;

/// CPU time of the calling thread, ns (first field of `/proc/thread-self/schedstat`).
fn thread_cpu_ns() -> u64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse().ok())
        .unwrap_or(0)
}

/// User and system CPU time of the calling thread, ms (`utime` and `stime` of
/// `/proc/thread-self/stat`, in 10 ms clock ticks: over a run of 200 frames that resolves the
/// writer's own cost from the kernel's page-cache work).
fn thread_user_sys_ms() -> (f64, f64) {
    let s = std::fs::read_to_string("/proc/thread-self/stat").unwrap_or_default();
    let after = s.rsplit_once(')').map_or("", |(_, r)| r);
    let f: Vec<u64> = after
        .split_whitespace()
        .skip(11)
        .take(2)
        .filter_map(|v| v.parse().ok())
        .collect();
    match f[..] {
        [u, s] => (u as f64 * 10.0, s as f64 * 10.0),
        _ => (0.0, 0.0),
    }
}

/// What a run wrote per frame: raw only, or raw, processed (same size, rgb8) and telemetry.
#[derive(Clone, Copy, PartialEq)]
enum Load {
    Raw,
    RawProcessedTelemetry,
}

/// Either writer, behind the three calls the run makes.
trait Writes {
    fn raw(&mut self, b: &RawFrameBuf, i: &FrameInfo);
    fn processed(&mut self, rgb: &[u8], t: u64);
    fn telemetry(&mut self, t: &Telemetry);
    fn done(self);
}

impl Writes for ClipWriter {
    fn raw(&mut self, b: &RawFrameBuf, i: &FrameInfo) {
        self.write_raw(b, i).unwrap()
    }
    fn processed(&mut self, rgb: &[u8], t: u64) {
        self.write_processed(rgb, t).unwrap()
    }
    fn telemetry(&mut self, t: &Telemetry) {
        self.write_telemetry(t).unwrap()
    }
    fn done(self) {
        self.finish().unwrap();
    }
}

impl Writes for OldWriter {
    fn raw(&mut self, b: &RawFrameBuf, i: &FrameInfo) {
        self.write_raw(b, i)
    }
    fn processed(&mut self, rgb: &[u8], t: u64) {
        self.write_processed(rgb, t)
    }
    fn telemetry(&mut self, t: &Telemetry) {
        self.write_telemetry(t)
    }
    fn done(self) {
        self.finish()
    }
}

fn run(name: &str, load: Load, mut w: impl Writes, buf: &RawFrameBuf, rgb: &[u8]) {
    let info = |seq: u64| FrameInfo {
        meta: FrameMeta {
            sequence: seq,
            timestamp_ns: seq * 33_333_333,
            exposure_s: 0.01,
            analogue_gain: 1.0,
        },
        bracket_index: 0,
        bracket_count: 1,
    };
    let mut write = |seq: u64| {
        w.raw(buf, &info(seq));
        if load == Load::RawProcessedTelemetry {
            w.processed(rgb, seq * 33_333_333);
            w.telemetry(&Telemetry {
                timestamp_ns: seq * 33_333_333,
                sequence: seq,
                ..Telemetry::default()
            });
        }
    };
    for seq in 0..WARM_UP {
        write(seq);
    }
    let frames = match load {
        Load::Raw => FRAMES,
        Load::RawProcessedTelemetry => FRAMES_WITH_PROCESSED,
    };
    let mut times = Vec::with_capacity(frames as usize);
    let cpu = thread_cpu_ns();
    let (user, sys) = thread_user_sys_ms();
    let allocs = thread_allocations();
    let start = Instant::now();
    for seq in WARM_UP..WARM_UP + frames {
        let t = Instant::now();
        write(seq);
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let wall = start.elapsed().as_secs_f64();
    let allocs = thread_allocations() - allocs;
    let cpu_ms = (thread_cpu_ns() - cpu) as f64 * 1e-6 / frames as f64;
    let (user2, sys2) = thread_user_sys_ms();
    let (user, sys) = ((user2 - user) / frames as f64, (sys2 - sys) / frames as f64);
    w.done();
    times.sort_by(f64::total_cmp);
    println!(
        "{name:>4} {}: {:6.1} frames/s, least {:.3} ms, median {:.3} ms, cpu {:.3} ms/frame \
         (user {:.2}, sys {:.2}), {:.2} allocations/frame",
        if load == Load::Raw {
            "raw          "
        } else {
            "raw+proc+tel "
        },
        frames as f64 / wall,
        times[0],
        times[times.len() / 2],
        cpu_ms,
        user,
        sys,
        allocs as f64 / frames as f64
    );
}

#[test]
#[ignore]
fn write_throughput_1320x736_new_and_old() {
    let f = FrameFormat {
        width: 1320,
        height: 736,
        bit_depth: 12,
        black_level: 64,
        white_level: 4095,
        cfa: CfaTile::default(),
    };
    let mut buf = RawFrameBuf::new(f);
    for (i, v) in buf.data_mut().iter_mut().enumerate() {
        *v = (i * 2654435761 % 4096) as u16;
    }
    let rgb: Vec<u8> = (0..3 * 1320 * 736).map(|i| (i * 7 % 256) as u8).collect();
    // MESOPIC_SPEED_DIR=/dev/shm (tmpfs) leaves out the disk's writeback throttling.
    let dir = std::env::var_os("MESOPIC_SPEED_DIR")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(std::env::temp_dir);
    let path = dir.join(format!("mesopic-writer-speed-{}.mcap", std::process::id()));
    // MESOPIC_SPEED_ONLY=new|old runs one writer (for profiling it alone).
    let only = std::env::var("MESOPIC_SPEED_ONLY").unwrap_or_default();
    for load in [Load::Raw, Load::RawProcessedTelemetry] {
        let opts = RecordingOptions {
            processed: (load == Load::RawProcessedTelemetry).then_some((1320, 736)),
            telemetry: load == Load::RawProcessedTelemetry,
            ..RecordingOptions::default()
        };
        // Turns: new, old, old, new, new, old (neither always goes first).
        for new in [true, false, false, true, true, false] {
            if only == if new { "old" } else { "new" } {
                continue;
            }
            if new {
                let w = ClipWriter::create(&path, f, &opts).unwrap();
                run("new", load, w, &buf, &rgb);
            } else {
                run("old", load, OldWriter::create(&path, f, &opts), &buf, &rgb);
            }
            std::fs::remove_file(&path).unwrap();
        }
    }
}
