//! Numeric robustness of the whole [`Pipeline`] (demosaic, HDR merge + LMSR, goal histograms,
//! adaptation, both renderings, tone mapping, RGB8) on any input, by property tests:
//!
//! - any 12-bit mosaic (all zero, all saturated, uniform noise, a single hot pixel on black,
//!   stripes) at any exposure and gain, with the viewer starting in any state inside the
//!   adaptation clamps, gives finite LMSR and luminance (not clamped, so they may be negative:
//!   `color.rs`), a viewer state that is finite and inside the clamps, finite positive goals, a
//!   finite non-negative mean kappa, and counts that fit the frame; a window of saturated frames has
//!   every pixel saturated;
//! - any u16 mosaic, even above the white level, and any timestamps (stalled, jumping
//!   backwards or by a day) are an error value or a finite frame, never a panic;
//! - the same frames give the same output (no state leaks between runs).
//!
//! Small frames (32x24) and few cases, so the file runs in seconds (also under qemu).

use mesopic_pipeline::color::{ColorTransform, Mat4};
use mesopic_pipeline::model::adaptation::{AdaptationParams, Class, Thresholds};
use mesopic_pipeline::pipeline::{
    FrameReport, Pipeline, PipelineSettings, SensorParams, StartState,
};
use mesopic_pipeline::radiance::Response;
use mesopic_pipeline::render::{DisplayParams, RenderSettings, ToneMapKind};
use mesopic_pipeline::{CfaTile, FrameMeta, MosaicView};
use proptest::prelude::*;

/// Frame size: whole 4x4 CFA tiles, several demosaic neighbourhoods, small enough for qemu.
const W: usize = 32;
const H: usize = 24;
/// A 12-bit sensor with a black level, like the simulated one.
const BLACK: u16 = 64;
const WHITE: u16 = 4095;
/// Exposures in the window: the video bracket.
const EXPOSURES: usize = 3;

/// Cases per property: each runs a fresh pipeline over a few frames.
const CASES: u32 = 48;

#[derive(Debug, Clone)]
enum Mosaic {
    Zero,
    Saturated,
    Uniform(u16),
    Noise(Vec<u16>),
    HotPixel { at: usize, value: u16 },
    Stripes { period: usize },
}

impl Mosaic {
    fn samples(&self) -> Vec<u16> {
        let n = W * H;
        match self {
            Mosaic::Zero => vec![0; n],
            Mosaic::Saturated => vec![WHITE; n],
            Mosaic::Uniform(v) => vec![*v; n],
            Mosaic::Noise(v) => v.clone(),
            Mosaic::HotPixel { at, value } => {
                let mut v = vec![BLACK; n];
                v[*at % n] = *value;
                v
            }
            Mosaic::Stripes { period } => (0..n)
                .map(|i| {
                    if ((i % W) / period).is_multiple_of(2) {
                        WHITE
                    } else {
                        0
                    }
                })
                .collect(),
        }
    }
}

fn mosaic() -> impl Strategy<Value = Mosaic> {
    prop_oneof![
        Just(Mosaic::Zero),
        Just(Mosaic::Saturated),
        (0..=WHITE).prop_map(Mosaic::Uniform),
        prop::collection::vec(0..=WHITE, W * H).prop_map(Mosaic::Noise),
        (0..W * H, BLACK..=WHITE).prop_map(|(at, value)| Mosaic::HotPixel { at, value }),
        (1..8usize).prop_map(|period| Mosaic::Stripes { period }),
    ]
}

/// log10 of a value in `lo..=hi`.
fn log_uniform(lo: f64, hi: f64) -> impl Strategy<Value = f64> {
    (lo.log10()..=hi.log10()).prop_map(|e| 10f64.powf(e))
}

/// A viewer state inside the adaptation clamps of the default parameters.
fn state() -> impl Strategy<Value = Thresholds> {
    let p = AdaptationParams::default();
    let (c0, c1) = p.clamps(Class::Cones);
    let (r0, r1) = p.clamps(Class::Rods);
    (log_uniform(c0, c1), log_uniform(r0, r1)).prop_map(|(cones, rods)| Thresholds { cones, rods })
}

fn tonemap() -> impl Strategy<Value = ToneMapKind> {
    prop_oneof![
        Just(ToneMapKind::default()),
        Just("reinhard".parse().unwrap()),
        Just(ToneMapKind::None),
    ]
}

fn pipeline(start: Thresholds, tonemap: ToneMapKind) -> Pipeline {
    let sensor = SensorParams {
        response: Response::linear(WHITE - BLACK).unwrap(),
        color: ColorTransform::new(Mat4::PAPER_A, 1e-3).unwrap(),
    };
    let settings = PipelineSettings {
        threads: 1,
        exposures: EXPOSURES,
        start: StartState::Explicit(start),
        render: RenderSettings {
            tonemap,
            ..RenderSettings::default()
        },
        ..PipelineSettings::default()
    };
    Pipeline::new(
        W,
        H,
        CfaTile::default(),
        sensor,
        DisplayParams::default(),
        settings,
    )
    .unwrap()
}

/// The physical properties every rendered frame keeps.
fn check_frame(p: &Pipeline, r: &FrameReport) -> Result<(), TestCaseError> {
    let params = AdaptationParams::default();
    // LMSR may be negative (the paper's A has negative coefficients, and a saturated or
    // out-of-gamut sensor colour maps outside the cone gamut), but it is finite.
    for (c, plane) in p.lmsr().planes.iter().enumerate() {
        let bad = plane.data().iter().find(|v| !v.is_finite());
        prop_assert!(bad.is_none(), "LMSR channel {c}: {bad:?}");
    }
    // Y = L + M inherits the sign of the unclamped LMSR (color.rs): finite is the guarantee.
    let y = p.luminance();
    let bad = y.data().iter().find(|v| !v.is_finite());
    prop_assert!(bad.is_none(), "luminance {bad:?}");
    let (c0, c1) = params.clamps(Class::Cones);
    let (r0, r1) = params.clamps(Class::Rods);
    let s = r.state;
    // The thresholds stay in the clamps (a relative hair for the log-domain steps).
    prop_assert!(
        s.cones.is_finite() && s.cones >= c0 * 0.999 && s.cones <= c1 * 1.001,
        "{s:?}"
    );
    prop_assert!(
        s.rods.is_finite() && s.rods >= r0 * 0.999 && s.rods <= r1 * 1.001,
        "{s:?}"
    );
    let g = r.goal;
    prop_assert!(g.cones.is_finite() && g.cones > 0.0, "goal {g:?}");
    prop_assert!(g.rods.is_finite() && g.rods > 0.0, "goal {g:?}");
    // kappa = Y(current state) / Y(fully adapted) (model.md): non-negative, 1 once adapted,
    // above 1 where the current state renders brighter than the adapted one.
    prop_assert!(
        r.kappa_mean.is_finite() && r.kappa_mean >= 0.0,
        "kappa {}",
        r.kappa_mean
    );
    prop_assert!(r.saturated_pixels <= (W * H) as u64);
    prop_assert!(r.visible_pixels <= (W * H) as u64);
    Ok(())
}

fn meta(sequence: u64, timestamp_ns: u64, exposure_s: f64, gain: f64) -> FrameMeta {
    FrameMeta {
        sequence,
        timestamp_ns,
        exposure_s,
        analogue_gain: gain,
    }
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: CASES,
        // No regression files in the source tree; a failure prints its minimal input.
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    /// Any 12-bit mosaic, exposure, gain and start state: a finite frame in range, every
    /// frame of a short sequence (the window filling, the viewer adapting).
    #[test]
    fn any_mosaic_and_state_give_finite_output_in_range(
        frames in prop::collection::vec(mosaic(), 1..=4),
        exposure in log_uniform(1e-5, 1.0),
        gain in log_uniform(1.0, 16.0),
        start in state(),
        tm in tonemap(),
        dt_ms in 1u64..5_000,
    ) {
        let mut p = pipeline(start, tm);
        let mut out = vec![0u8; 3 * W * H];
        for (k, m) in frames.iter().enumerate() {
            let data = m.samples();
            let view = MosaicView::new(&data, W, H, W, 12, BLACK, WHITE).unwrap();
            // A bracket: each frame 4x the previous exposure.
            let e = exposure * 4f64.powi((k % EXPOSURES) as i32);
            let r = p
                .process(&view, &meta(k as u64, k as u64 * dt_ms * 1_000_000, e, gain), &mut out)
                .map_err(|e| TestCaseError::fail(format!("frame {k} ({m:?}): {e}")))?;
            check_frame(&p, &r)?;
            if frames[..=k].iter().all(|m| matches!(m, Mosaic::Saturated)) {
                prop_assert_eq!(r.saturated_pixels, (W * H) as u64, "frame {}", k);
            }
        }
    }

    /// Any u16 samples (above the white level too) and any timestamps: an error value or a
    /// finite frame, never a panic; a frame that renders keeps the properties above.
    #[test]
    fn any_u16_and_any_timestamps_are_an_error_or_a_finite_frame(
        data in prop::collection::vec(any::<u16>(), W * H),
        times in prop::collection::vec(
            prop_oneof![Just(0u64), Just(u64::MAX / 2), 0u64..u64::MAX, 0u64..10_000_000_000],
            1..=4,
        ),
        start in state(),
    ) {
        let mut p = pipeline(start, ToneMapKind::default());
        let mut out = vec![0u8; 3 * W * H];
        let view = MosaicView::new(&data, W, H, W, 12, BLACK, WHITE).unwrap();
        for (k, &t) in times.iter().enumerate() {
            if let Ok(r) = p.process(&view, &meta(k as u64, t, 0.01, 1.0), &mut out) {
                check_frame(&p, &r)?;
            }
        }
    }

    /// The pipeline is a function of its input: the same frames from a reset give the same
    /// bytes.
    #[test]
    fn the_same_frames_after_a_reset_give_the_same_bytes(
        frames in prop::collection::vec(mosaic(), 1..=3),
        start in state(),
    ) {
        let mut p = pipeline(start, ToneMapKind::default());
        let run = |p: &mut Pipeline| -> Vec<u8> {
            let mut out = vec![0u8; 3 * W * H];
            let mut all = Vec::new();
            for (k, m) in frames.iter().enumerate() {
                let data = m.samples();
                let view = MosaicView::new(&data, W, H, W, 12, BLACK, WHITE).unwrap();
                // Distinct exposures in the window: a bracket of 4x steps.
                let e = 0.001 * 4f64.powi((k % EXPOSURES) as i32);
                p.process(&view, &meta(k as u64, k as u64 * 40_000_000, e, 1.0), &mut out)
                    .unwrap();
                all.extend_from_slice(&out);
            }
            all
        };
        let first = run(&mut p);
        p.reset();
        let second = run(&mut p);
        prop_assert!(first == second);
    }
}
