//! The whole frame, raw exposure in and RGB8 out, at output = sensor rate: every iteration
//! pushes the next exposure of a cycling 3-exposure bracket and renders (demosaic with the
//! impulse denoiser, HDR merge + LMSR, goal histograms, adaptation, both renderings, Durand
//! tone mapping, kappa, RGB8). 1320x736 and 1920x1080, one and two threads. Issue 7's goals:
//! 1320x736 at most 14 ms on one core and 8 ms on two, 1920x1080 at most 16 ms on two.
//!
//! The scene is `frame_scene` (shared with `tests/alloc_frame.rs`). The viewer starts adapted
//! to daylight, so it is still adapting during the whole run and both renderings always run.

#[path = "frame_scene/mod.rs"]
mod frame_scene;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};

use frame_scene::Scene;

/// Frame sizes: the Bobcat sensor mode the project targets, and full HD.
const SIZES: [(usize, usize); 2] = [(1320, 736), (1920, 1080)];
/// Exposures in the bracket: the video case.
const EXPOSURES: usize = 3;

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("frame_3exp");
    // Whole frames take milliseconds: 10 samples keep a run short on the shared machine.
    g.sample_size(10);
    for (w, h) in SIZES {
        let scene = Scene::new(w, h, EXPOSURES);
        g.throughput(Throughput::Elements((w * h) as u64));
        for threads in [1usize, 2] {
            let mut p = scene.pipeline(threads);
            let mut out = vec![0u8; 3 * w * h];
            // Fill the window before timing.
            let mut i = 0u64;
            while i < EXPOSURES as u64 {
                p.process(&scene.view(i), &scene.meta(i), &mut out).unwrap();
                i += 1;
            }
            g.bench_function(format!("{w}x{h}/{threads}t"), |b| {
                b.iter(|| {
                    let r = p.process(&scene.view(i), &scene.meta(i), &mut out).unwrap();
                    i += 1;
                    r
                })
            });
        }
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
