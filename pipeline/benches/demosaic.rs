//! Criterion benchmarks of the demosaic stage: the default denoiser and the paper's `median7`,
//! at the paper camera's 1320x736 and at 1920x1080, on one thread and on all threads.
//!
//! `cargo bench -p mesopic-pipeline --bench demosaic`

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use mesopic_pipeline::demosaic::{DemosaicConfig, Demosaicer, Denoise};
use mesopic_pipeline::{CfaTile, MosaicView, Rgbp};

/// A mosaic with texture everywhere (a smooth gradient plus a hash), so no branch is
/// unusually predictable.
fn mosaic(w: usize, h: usize) -> Vec<u16> {
    (0..w * h)
        .map(|i| {
            let (x, y) = (i % w, i / w);
            let hash = (i as u32).wrapping_mul(2_654_435_761) >> 24;
            ((x * 3 + y * 2) % 3000 + hash as usize) as u16
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let threads_all = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let mut group = c.benchmark_group("demosaic");
    group.sample_size(20);
    for (w, h) in [(1320usize, 736usize), (1920, 1080)] {
        let data = mosaic(w, h);
        let m = MosaicView::new(&data, w, h, w, 12, 64, 4095).unwrap();
        group.throughput(Throughput::Elements((w * h) as u64));
        for denoise in [Denoise::Impulse, Denoise::Median7] {
            for threads in [1, threads_all] {
                let cfg = DemosaicConfig {
                    denoise,
                    threads,
                    ..Default::default()
                };
                let mut d = Demosaicer::new(w, h, CfaTile::default(), cfg).unwrap();
                let mut out = Rgbp::new(w, h);
                let id = BenchmarkId::new(format!("{denoise:?}/{threads}t"), format!("{w}x{h}"));
                group.bench_function(id, |b| b.iter(|| d.process(&m, &mut out).unwrap()));
            }
        }
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
