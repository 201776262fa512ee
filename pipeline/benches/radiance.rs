//! HDR merge of a 3-exposure bracket plus RGBP -> LMSR at 1320x736, on one and two threads:
//! the two-pass path (merge, then the 4x4 matrix) and the fused one-pass path. Goal: at most
//! 1 ms per frame on both cores.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};

use mesopic_pipeline::color::{ColorTransform, Mat4};
use mesopic_pipeline::radiance::{ExposureWindow, HdrMerger, Response};
use mesopic_pipeline::{FrameMeta, Isa, Plane, Rgbp};

/// The benchmark frame: 1320x736, the sensor mode the project targets.
const W: usize = 1320;
const H: usize = 736;
/// 12-bit sensor after black subtraction.
const MAX_DN: u16 = 4095;

fn bracket() -> ExposureWindow {
    let mut win = ExposureWindow::new(W, H, 3).unwrap();
    let mut s = 1u32;
    for (k, t) in [0.001, 0.008, 0.064].into_iter().enumerate() {
        let mut f = Rgbp::new(W, H);
        for p in &mut f.planes {
            for v in p.data_mut() {
                s = s.wrapping_mul(1664525).wrapping_add(1013904223);
                // DN spread over the range: the longest exposure clips ~30%, some are black.
                *v = ((s >> 16) as f32 * (k as f32 + 1.0) * 0.03).min(MAX_DN as f32) as u16;
            }
        }
        let meta = FrameMeta {
            sequence: k as u64,
            timestamp_ns: 0,
            exposure_s: t,
            analogue_gain: 1.0,
        };
        win.push(&f, meta).unwrap();
    }
    win
}

fn bench(c: &mut Criterion) {
    let win = bracket();
    let linear = Response::linear(MAX_DN).unwrap();
    let lut = Response::from_luts(
        MAX_DN,
        std::array::from_fn(|_| (0..=MAX_DN).map(|z| f32::from(z).powf(1.05)).collect()),
    )
    .unwrap();
    let mut rgbp = Rgbp::new(W, H);
    let mut lmsr = Rgbp::new(W, H);
    let mut y = Plane::new(W, H);
    let mut mask = Plane::new(W, H);
    let mut g = c.benchmark_group("radiance_1320x736_3exp");
    g.throughput(Throughput::Elements((W * H) as u64));
    for threads in [1usize, 2] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        let merger = HdrMerger::new(threads).unwrap();
        let t = ColorTransform {
            threads,
            ..ColorTransform::new(Mat4::PAPER_A, 1.0).unwrap()
        };
        g.bench_function(format!("merge+matrix/{threads}t"), |b| {
            b.iter(|| {
                pool.install(|| {
                    merger.merge(&win, &linear, &mut rgbp, &mut mask).unwrap();
                    t.apply(&rgbp, &mut lmsr, &mut y).unwrap();
                })
            })
        });
        g.bench_function(format!("fused/{threads}t"), |b| {
            b.iter(|| {
                pool.install(|| {
                    merger
                        .merge_lmsr(&win, &linear, &t, &mut lmsr, &mut y, &mut mask)
                        .unwrap()
                })
            })
        });
        let scalar = merger.clone().with_isa(Isa::Scalar).unwrap();
        g.bench_function(format!("fused_scalar_isa/{threads}t"), |b| {
            b.iter(|| {
                pool.install(|| {
                    scalar
                        .merge_lmsr(&win, &linear, &t, &mut lmsr, &mut y, &mut mask)
                        .unwrap()
                })
            })
        });
        g.bench_function(format!("fused_lut/{threads}t"), |b| {
            b.iter(|| {
                pool.install(|| {
                    merger
                        .merge_lmsr(&win, &lut, &t, &mut lmsr, &mut y, &mut mask)
                        .unwrap()
                })
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
