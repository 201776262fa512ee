//! The model stages from LMSR to RGB8 at 1320x736 on one and two threads: Algorithm 1 at the
//! goal and the current state (two renderings, for kappa), Durand & Dorsey tone mapping with
//! the bilateral grid, the video rule and the display encoder. Goal: at most 3.5 ms per frame
//! on both cores. A second group runs the adapted case (kappa = 1, one rendering) and the
//! other tone mappers for comparison, and a third every instruction set on one thread (the
//! scalar one is the per-pixel reference).

use criterion::{criterion_group, criterion_main, Criterion, Throughput};

use mesopic_pipeline::model::adaptation::Thresholds;
use mesopic_pipeline::render::{
    DisplayParams, Output, RenderSettings, Renderer, ToneMapKind, View,
};
use mesopic_pipeline::{Isa, Plane, Rgbp};

/// The benchmark frame: 1320x736, the sensor mode the project targets.
const W: usize = 1320;
const H: usize = 736;

/// An evening scene: D65 surfaces from 1e-3 to 30 cd/m^2 (smooth gradients, a bright window,
/// colour patches) with 5% noise; R = 2.465 Y.
fn scene() -> (Rgbp<f32>, Plane<f32>, Plane<u8>) {
    let d65 = [1.011937f32, 0.866617, 0.555807];
    let mut lmsr = Rgbp::new(W, H);
    let mut y = Plane::new(W, H);
    let mut mask = Plane::new(W, H);
    let mut s = 1u32;
    for i in 0..W * H {
        let (px, py) = ((i % W) as f32 / W as f32, (i / W) as f32 / H as f32);
        s = s.wrapping_mul(1664525).wrapping_add(1013904223);
        let noise = 1.0 + 0.05 * ((s >> 8) as f32 / 16_777_216.0 - 0.5);
        let window = if px > 0.6 && py < 0.4 { 300.0 } else { 1.0 };
        let lum = 10f32.powf(-3.0 + 2.5 * px + 0.5 * (py * 9.0).sin()) * window * noise;
        let tint = [
            1.0 + 0.3 * (px * 20.0).sin(),
            1.0,
            1.0 + 0.3 * (py * 15.0).cos(),
        ];
        for c in 0..3 {
            lmsr.planes[c].data_mut()[i] = d65[c] * tint[c] * lum;
        }
        lmsr.planes[3].data_mut()[i] = 2.465 * lum;
        y.data_mut()[i] = 0.689903 * lmsr.planes[0].data()[i] + 0.348322 * lmsr.planes[1].data()[i];
        if lum > 5000.0 {
            mask.data_mut()[i] = 8;
        }
    }
    (lmsr, y, mask)
}

fn bench(c: &mut Criterion) {
    let (lmsr, y, mask) = scene();
    let goal = Thresholds {
        cones: 0.02,
        rods: 0.01,
    };
    // A viewer still dark-adapting toward the goal: both renderings run.
    let adapting = View {
        now: Thresholds {
            cones: 0.2,
            rods: 0.03,
        },
        goal,
    };
    let mut out = vec![0u8; 3 * W * H];
    let mut g = c.benchmark_group("model_lmsr_to_rgb8_1320x736");
    g.throughput(Throughput::Elements((W * H) as u64));
    for threads in [1usize, 2] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        let settings = RenderSettings {
            threads,
            ..RenderSettings::default()
        };
        let mut r = Renderer::new(W, H, DisplayParams::default(), settings).unwrap();
        g.bench_function(format!("durand_kappa_{threads}t"), |b| {
            b.iter(|| {
                pool.install(|| {
                    r.render(
                        &lmsr,
                        &y,
                        &mask,
                        &adapting,
                        Some(1.0 / 30.0),
                        Output::Rgb8(&mut out),
                    )
                    .unwrap()
                })
            })
        });
    }
    g.finish();

    let mut g = c.benchmark_group("model_variants_1320x736_2t");
    g.throughput(Throughput::Elements((W * H) as u64));
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap();
    for (name, tonemap, view) in [
        (
            "durand_adapted",
            ToneMapKind::default(),
            View::adapted(goal),
        ),
        ("reinhard_kappa", "reinhard".parse().unwrap(), adapting),
        ("none_kappa", ToneMapKind::None, adapting),
    ] {
        let settings = RenderSettings {
            threads: 2,
            tonemap,
            ..RenderSettings::default()
        };
        let mut r = Renderer::new(W, H, DisplayParams::default(), settings).unwrap();
        g.bench_function(name, |b| {
            b.iter(|| {
                pool.install(|| {
                    r.render(
                        &lmsr,
                        &y,
                        &mask,
                        &view,
                        Some(1.0 / 30.0),
                        Output::Rgb8(&mut out),
                    )
                    .unwrap()
                })
            })
        });
    }
    g.finish();

    let mut g = c.benchmark_group("model_isa_1320x736_1t");
    g.throughput(Throughput::Elements((W * H) as u64));
    // The scalar reference takes about 150 ms a frame: ten samples are enough.
    g.sample_size(10);
    for isa in Isa::all_supported() {
        let mut r =
            Renderer::new(W, H, DisplayParams::default(), RenderSettings::default()).unwrap();
        r.set_isa(isa).unwrap();
        g.bench_function(format!("durand_kappa_{}", isa.name()), |b| {
            b.iter(|| {
                r.render(
                    &lmsr,
                    &y,
                    &mask,
                    &adapting,
                    Some(1.0 / 30.0),
                    Output::Rgb8(&mut out),
                )
                .unwrap()
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
