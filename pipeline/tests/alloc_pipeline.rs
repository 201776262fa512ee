//! Proves the whole pipeline allocates nothing per frame: a counting global allocator around
//! the system one, and 100 frames of `Pipeline::process` (demosaic, window, merge + LMSR,
//! histograms, adaptation, both renderings, Durand tone mapping, kappa, RGB8) after warm-up,
//! serial (`threads = 1`, so rayon is never called), with the viewer adapting (so both
//! renderings run every frame).

use mesopic_pipeline::alloc_count::{thread_allocations, CountingAllocator};
use mesopic_pipeline::color::{ColorTransform, Mat4};
use mesopic_pipeline::pipeline::{Pipeline, PipelineSettings, SensorParams, StartState};
use mesopic_pipeline::radiance::Response;
use mesopic_pipeline::render::{DisplayParams, RenderSettings, ToneMapKind};
use mesopic_pipeline::{CfaTile, FrameMeta, MosaicView};

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

#[test]
fn a_hundred_frames_allocate_nothing_after_warm_up() {
    // 96 x 64: several grid cells and bands; a 12-bit sensor with black 64.
    let (w, h) = (96usize, 64usize);
    let exposures = [0.002, 0.008, 0.032];
    let frames: Vec<Vec<u16>> = (0..3)
        .map(|k| {
            (0..w * h)
                .map(|i| {
                    let (x, y) = (i % w, i / w);
                    let scene = 20.0
                        + 2000.0 * ((x as f64 / 9.0).sin().abs() + (y as f64 / 7.0).cos().abs());
                    (64.0 + scene * exposures[k] / 0.008).min(4095.0) as u16
                })
                .collect()
        })
        .collect();
    for tonemap in [
        ToneMapKind::default(),
        "reinhard".parse().unwrap(),
        ToneMapKind::None,
    ] {
        let sensor = SensorParams {
            response: Response::linear(4095 - 64).unwrap(),
            color: ColorTransform::new(Mat4::PAPER_A, 1e-3).unwrap(),
        };
        let settings = PipelineSettings {
            threads: 1,
            exposures: 3,
            // A viewer far from the scene's goal: kappa needs both renderings every frame.
            start: StartState::AdaptedTo { y: 1e5, r: None },
            render: RenderSettings {
                tonemap,
                ..RenderSettings::default()
            },
            measure_stages: true,
            ..PipelineSettings::default()
        };
        let mut p = Pipeline::new(
            w,
            h,
            CfaTile::default(),
            sensor,
            DisplayParams::default(),
            settings,
        )
        .unwrap();
        let mut out = vec![0u8; 3 * w * h];
        let mut step = |n: u64| {
            let k = (n % 3) as usize;
            let view = MosaicView::new(&frames[k], w, h, w, 12, 64, 4095).unwrap();
            let meta = FrameMeta {
                sequence: n,
                timestamp_ns: n * 33_333_333,
                exposure_s: exposures[k],
                analogue_gain: 1.0,
            };
            p.process(&view, &meta, &mut out).unwrap()
        };
        for n in 0..10 {
            step(n);
        }
        let before = thread_allocations();
        let mut kappa = 0.0;
        for n in 10..110 {
            kappa = step(n).kappa_mean;
        }
        let after = thread_allocations();
        assert_eq!(
            after - before,
            0,
            "{} allocations in 100 frames ({})",
            after - before,
            tonemap.name()
        );
        // The viewer is still adapting (the second rendering really ran).
        assert!(kappa < 0.999, "kappa {kappa}");
    }
}
