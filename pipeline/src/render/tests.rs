//! Frame-level tests of the renderer: the video rule on a static scene while the viewer
//! adapts, the saturated-pixel mask, grey-world white balance, threads.

use super::*;
use crate::model::adaptation::{AdaptationParams, AdaptationState, Class, GoalHistogram};
use crate::model::purkinje::PurkinjeParams;

const D65: [f32; 3] = [1.011937, 0.866617, 0.555807];

/// A static scene: a ramp of D65 greys from 1e-3 to 1 cd/m^2 on the left half, and on the
/// right half colour patches (L, M, S tinted) at 0.3 cd/m^2; R = 2.465 Y. Returns planes and Y.
fn scene(w: usize, h: usize) -> (Rgbp<f32>, Plane<f32>) {
    let mut lmsr = Rgbp::new(w, h);
    let mut y = Plane::new(w, h);
    for yy in 0..h {
        for x in 0..w {
            let i = yy * w + x;
            let (lms, lum) = if x < w / 2 {
                let lum = 10f32.powf(-3.0 + 3.0 * (yy * (w / 2) + x) as f32 / ((w / 2) * h) as f32);
                (D65.map(|v| v * lum), lum)
            } else {
                let tint = match (yy * 4 / h) % 4 {
                    0 => [1.4, 0.8, 0.4],
                    1 => [0.7, 1.1, 0.9],
                    2 => [0.8, 0.8, 2.0],
                    _ => [1.0, 1.0, 1.0],
                };
                let lms: [f32; 3] = std::array::from_fn(|c| D65[c] * tint[c] * 0.3);
                (lms, 0.689903 * lms[0] + 0.348322 * lms[1])
            };
            for c in 0..3 {
                lmsr.planes[c].data_mut()[i] = lms[c];
            }
            lmsr.planes[3].data_mut()[i] = 2.465 * lum;
            y.data_mut()[i] = lum;
        }
    }
    (lmsr, y)
}

fn goal_of(p: &AdaptationParams, lmsr: &Rgbp<f32>, y: &Plane<f32>) -> Thresholds {
    let mut c = GoalHistogram::new(p, Class::Cones).unwrap();
    let mut r = GoalHistogram::new(p, Class::Rods).unwrap();
    c.add_slice(y.data());
    r.add_slice(lmsr.planes[3].data());
    Thresholds {
        cones: c.goal(),
        rods: r.goal(),
    }
}

fn chroma(px: &[f32]) -> [f32; 2] {
    let s = px[0] + px[1] + px[2];
    [px[0] / s, px[1] / s]
}

#[test]
fn static_scene_converges_to_kappa_one_and_keeps_hue_while_adapting() {
    let (w, h) = (64, 48);
    let (lmsr, y) = scene(w, h);
    let mask = Plane::new(w, h);
    let p = AdaptationParams::default();
    let goal = goal_of(&p, &lmsr, &y);
    let mut state = AdaptationState::adapted_to(&p, 1e4, None).unwrap();
    let mut r = Renderer::new(w, h, DisplayParams::default(), RenderSettings::default()).unwrap();
    let mut out = vec![0.0f32; 3 * w * h];
    // A fully visible coloured pixel (right half, first band) and a mesopic grey.
    let probe = (h / 8) * w + 3 * w / 4;
    let mut first_hue: Option<[f32; 2]> = None;
    let mut kappas = Vec::new();
    let dt = 5.0;
    for f in 0..600 {
        if f > 0 {
            state.advance(&p, goal, dt);
        }
        let view = View {
            now: state.thresholds(),
            goal,
        };
        let rep = r
            .render(&lmsr, &y, &mask, &view, Some(dt), Output::Linear(&mut out))
            .unwrap();
        kappas.push(rep.kappa_mean);
        let px = &out[3 * probe..3 * probe + 3];
        if px.iter().sum::<f32>() > 1e-6 {
            let c = chroma(px);
            match first_hue {
                None => first_hue = Some(c),
                Some(h0) => {
                    assert!(
                        (c[0] - h0[0]).abs() < 1e-4 && (c[1] - h0[1]).abs() < 1e-4,
                        "frame {f}: chromaticity {c:?} vs {h0:?}"
                    );
                }
            }
        }
    }
    // From a daylight-adapted viewer the dim scene starts dim (cones blind, only the rods at
    // their ceiling threshold see the brighter part), brightening as the viewer adapts...
    assert!(kappas[0] < 0.5, "kappa at t = 0: {}", kappas[0]);
    assert!(
        kappas[60] > kappas[0] && kappas[300] > kappas[60],
        "{} {} {}",
        kappas[0],
        kappas[60],
        kappas[300]
    );
    // ...and after 50 minutes the viewer is adapted: kappa = 1.
    let last = *kappas.last().unwrap();
    assert!((last - 1.0).abs() < 1e-3, "kappa after 50 min: {last}");
    assert!(first_hue.is_some(), "the probe pixel never became visible");
    // The rule matters: rendering each frame as if adapted to l(t) (no kappa) changes the
    // probe's hue as the rod share changes, which the video rule prevents.
    let mut naive_hues = Vec::new();
    let mut state = AdaptationState::adapted_to(&p, 1.0, None).unwrap();
    for _ in 0..40 {
        state.advance(&p, goal, 30.0);
        let now = state.thresholds();
        r.render(
            &lmsr,
            &y,
            &mask,
            &View::adapted(now),
            None,
            Output::Linear(&mut out),
        )
        .unwrap();
        let px = &out[3 * probe..3 * probe + 3];
        if px.iter().sum::<f32>() > 1e-6 {
            naive_hues.push(chroma(px));
        }
    }
    let spread = naive_hues
        .iter()
        .map(|c| (c[0] - naive_hues[0][0]).abs() + (c[1] - naive_hues[0][1]).abs())
        .fold(0.0f32, f32::max);
    assert!(
        spread > 1e-3,
        "naive per-frame rendering kept the hue: {spread}"
    );
}

#[test]
fn saturated_pixels_are_white_and_counted() {
    let (w, h) = (32, 16);
    let (lmsr, y) = scene(w, h);
    let mut mask = Plane::new(w, h);
    for i in [0usize, 17, 300, 511] {
        mask.data_mut()[i] = 8;
    }
    let p = AdaptationParams::default();
    let goal = goal_of(&p, &lmsr, &y);
    let mut r = Renderer::new(w, h, DisplayParams::default(), RenderSettings::default()).unwrap();
    let mut out = vec![0u8; 3 * w * h];
    let rep = r
        .render(
            &lmsr,
            &y,
            &mask,
            &View::adapted(goal),
            None,
            Output::Rgb8(&mut out),
        )
        .unwrap();
    assert_eq!(rep.saturated_pixels, 4);
    for i in [0usize, 17, 300, 511] {
        assert_eq!(&out[3 * i..3 * i + 3], &[255, 255, 255]);
    }
    assert!((rep.kappa_mean - 1.0).abs() < 1e-9);
    // Wrong sizes are errors, not panics.
    let mut short = vec![0u8; 10];
    assert!(r
        .render(
            &lmsr,
            &y,
            &mask,
            &View::adapted(goal),
            None,
            Output::Rgb8(&mut short)
        )
        .is_err());
    let small = Plane::new(w, h - 1);
    assert!(r
        .render(
            &lmsr,
            &small,
            &mask,
            &View::adapted(goal),
            None,
            Output::Rgb8(&mut out)
        )
        .is_err());
}

#[test]
fn grey_world_renders_a_tinted_grey_neutral() {
    // Every pixel a grey under a reddish illuminant (L up, S down), at 50 cd/m^2.
    let (w, h) = (16, 16);
    let tint = [1.3f32, 1.0, 0.5];
    let mut lmsr = Rgbp::new(w, h);
    let mut y = Plane::new(w, h);
    for i in 0..w * h {
        let k = 50.0 * (0.5 + (i % 7) as f32 / 7.0);
        let lms: [f32; 3] = std::array::from_fn(|c| D65[c] * tint[c] * k);
        for c in 0..3 {
            lmsr.planes[c].data_mut()[i] = lms[c];
        }
        lmsr.planes[3].data_mut()[i] = 2.465 * k;
        y.data_mut()[i] = 0.689903 * lms[0] + 0.348322 * lms[1];
    }
    let mask = Plane::new(w, h);
    let p = AdaptationParams::default();
    let goal = goal_of(&p, &lmsr, &y);
    let mut out = vec![0.0f32; 3 * w * h];
    let spread = |wb: WhiteBalance, out: &mut Vec<f32>| {
        let settings = RenderSettings {
            white_balance: WhiteBalanceParams {
                mode: wb,
                degree: 1.0,
            },
            mode: Mode::Photopic,
            ..RenderSettings::default()
        };
        let mut r = Renderer::new(w, h, DisplayParams::default(), settings).unwrap();
        r.render(
            &lmsr,
            &y,
            &mask,
            &View::adapted(goal),
            None,
            Output::Linear(out),
        )
        .unwrap();
        let px = &out[0..3];
        (px[0] - px[2]).abs() / (px[0] + px[1] + px[2])
    };
    let reference = spread(WhiteBalance::Reference, &mut out);
    let grey = spread(WhiteBalance::GreyWorld, &mut out);
    let fixed = spread(
        WhiteBalance::Fixed([
            f64::from(D65[0] * tint[0]),
            f64::from(D65[1] * tint[1]),
            f64::from(D65[2] * tint[2]),
        ]),
        &mut out,
    );
    assert!(
        reference > 0.1,
        "the tint shows without white balance: {reference}"
    );
    assert!(
        grey < 1e-4 && fixed < 1e-4,
        "grey world {grey}, fixed {fixed}"
    );
}

#[test]
fn two_threads_render_what_one_does() {
    let (w, h) = (96, 64);
    let (lmsr, y) = scene(w, h);
    let mask = Plane::new(w, h);
    let p = AdaptationParams::default();
    let goal = goal_of(&p, &lmsr, &y);
    let now = Thresholds {
        cones: goal.cones * 3.0,
        rods: goal.rods * 2.0,
    };
    let view = View { now, goal };
    let mut one = vec![0u8; 3 * w * h];
    let mut two = vec![0u8; 3 * w * h];
    let mut r1 = Renderer::new(w, h, DisplayParams::default(), RenderSettings::default()).unwrap();
    r1.render(&lmsr, &y, &mask, &view, None, Output::Rgb8(&mut one))
        .unwrap();
    let settings = RenderSettings {
        threads: 2,
        ..RenderSettings::default()
    };
    let mut r2 = Renderer::new(w, h, DisplayParams::default(), settings).unwrap();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap();
    pool.install(|| r2.render(&lmsr, &y, &mask, &view, None, Output::Rgb8(&mut two)))
        .unwrap();
    // The grid sums are split differently: at most one code apart, rarely.
    let diff = one.iter().zip(&two).filter(|(a, b)| a != b).count();
    assert!(one.iter().zip(&two).all(|(a, b)| a.abs_diff(*b) <= 1));
    assert!(diff * 100 < one.len(), "{diff} of {} differ", one.len());
}

#[test]
fn bad_settings_are_errors() {
    let d = DisplayParams::default();
    let s = RenderSettings::default();
    assert!(Renderer::new(0, 4, d, s).is_err());
    assert!(Renderer::new(4, 4, d, RenderSettings { threads: 0, ..s }).is_err());
    let wb = WhiteBalanceParams {
        mode: WhiteBalance::Fixed([1.0, -1.0, 1.0]),
        degree: 1.0,
    };
    assert!(Renderer::new(
        4,
        4,
        d,
        RenderSettings {
            white_balance: wb,
            ..s
        }
    )
    .is_err());
    let wb = WhiteBalanceParams {
        degree: 2.0,
        ..WhiteBalanceParams::default()
    };
    assert!(Renderer::new(
        4,
        4,
        d,
        RenderSettings {
            white_balance: wb,
            ..s
        }
    )
    .is_err());
    assert!(Renderer::new(
        4,
        4,
        d,
        RenderSettings {
            pupil: Pupil::FixedDiameterMm(0.0),
            ..s
        }
    )
    .is_err());
    assert_eq!(
        "reinhard".parse::<ToneMapKind>().unwrap().name(),
        "reinhard"
    );
    assert!("drago".parse::<ToneMapKind>().is_err());
    // Thresholds that are not positive are errors at render time.
    let (lmsr, y) = scene(4, 4);
    let mask = Plane::new(4, 4);
    let mut r = Renderer::new(4, 4, d, s).unwrap();
    let bad = Thresholds {
        cones: 0.0,
        rods: 1.0,
    };
    let mut out = vec![0u8; 48];
    assert!(r
        .render(
            &lmsr,
            &y,
            &mask,
            &View::adapted(bad),
            None,
            Output::Rgb8(&mut out)
        )
        .is_err());
    // The command-line form of the mesopic compression.
    assert_eq!("off".parse(), Ok(MesopicCompression::Off));
    assert_eq!("dim".parse(), Ok(MesopicCompression::DIM_DEFAULT));
    assert_eq!(
        "dim:10:0.5".parse(),
        Ok(MesopicCompression::Dim {
            photopic_cd_m2: 10.0,
            exponent: 0.5
        })
    );
    for bad in [
        "",
        "on",
        "dim:3",
        "dim:0:0.25",
        "dim:3:-1",
        "dim:x:1",
        "dim:3:0.25:1",
        "off:1",
    ] {
        let e = bad.parse::<MesopicCompression>().unwrap_err();
        assert!(e.contains("expected off, dim"), "{bad}: {e}");
    }
    // The mesopic dimming: 1 at and above 3 cd/m^2 adapting, 10^-0.25 per decade below.
    let m = MesopicCompression::DIM_DEFAULT;
    assert_eq!(m.factor(1.0, 1600.0), 1.0);
    assert!((m.factor(0.3 / 40.0, 1600.0) - 10f64.powf(-0.25)).abs() < 1e-12);
}

/// CPU time of this thread so far, ns (`/proc/thread-self/schedstat`; wall time elsewhere):
/// on a shared machine the time this thread spent on a CPU, whatever else runs.
fn thread_cpu_ns(wall: std::time::Instant) -> f64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse::<f64>().ok())
        .unwrap_or_else(|| wall.elapsed().as_nanos() as f64)
}

/// The benchmark's evening scene (`benches/model.rs`): D65 surfaces from 1e-3 to 30 cd/m^2
/// with a 300x brighter window, colour tints and 5% noise; R = 2.465 Y; saturated above
/// 5000 cd/m^2.
fn evening(w: usize, h: usize) -> (Rgbp<f32>, Plane<f32>, Plane<u8>) {
    let mut lmsr = Rgbp::new(w, h);
    let mut y = Plane::new(w, h);
    let mut mask = Plane::new(w, h);
    let mut s = 1u32;
    for i in 0..w * h {
        let (px, py) = ((i % w) as f32 / w as f32, (i / w) as f32 / h as f32);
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
            lmsr.planes[c].data_mut()[i] = D65[c] * tint[c] * lum;
        }
        lmsr.planes[3].data_mut()[i] = 2.465 * lum;
        y.data_mut()[i] = 0.689903 * lmsr.planes[0].data()[i] + 0.348322 * lmsr.planes[1].data()[i];
        if lum > 5000.0 {
            mask.data_mut()[i] = 8;
        }
    }
    (lmsr, y, mask)
}

/// The benchmark's view: a viewer still dark-adapting toward the goal (both renderings).
fn adapting_view() -> View {
    View {
        now: Thresholds {
            cones: 0.2,
            rods: 0.03,
        },
        goal: Thresholds {
            cones: 0.02,
            rods: 0.01,
        },
    }
}

#[test]
#[ignore = "timing; run with --ignored --nocapture (criterion: cargo bench --bench model)"]
fn speed_on_a_1320x736_frame_one_thread() {
    let (w, h) = (1320, 736);
    let (lmsr, y, mask) = evening(w, h);
    let view = adapting_view();
    let mut out = vec![0u8; 3 * w * h];
    let wall = std::time::Instant::now();
    // MESOPIC_ISA=avx2 (etc.) measures one instruction set only (for a profiler).
    let only = std::env::var("MESOPIC_ISA").ok();
    for isa in Isa::all_supported().filter(|i| only.as_deref().is_none_or(|o| o == i.name())) {
        let mut r =
            Renderer::new(w, h, DisplayParams::default(), RenderSettings::default()).unwrap();
        r.set_isa(isa).unwrap();
        // MESOPIC_FRAMES=n measures n frames (e.g. a few under callgrind).
        let reps = std::env::var("MESOPIC_FRAMES")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(if isa == Isa::Scalar { 5 } else { 60 });
        let mut times = Vec::new();
        for _ in 0..reps + 1 {
            let t = thread_cpu_ns(wall);
            r.render(
                &lmsr,
                &y,
                &mask,
                &view,
                Some(1.0 / 30.0),
                Output::Rgb8(&mut out),
            )
            .unwrap();
            times.push((thread_cpu_ns(wall) - t) * 1e-6);
        }
        times.remove(0);
        times.sort_by(f64::total_cmp);
        println!(
            "render (durand, kappa) {isa}: least {:.2} ms, median {:.2} ms per frame (thread CPU time, {reps} frames)",
            times[0],
            times[times.len() / 2]
        );
    }
}

#[test]
#[ignore = "timing; run with --ignored --nocapture (criterion: cargo bench --bench model)"]
fn speed_on_a_1320x736_frame_fixed_pupil() {
    // Equal pupils (a fixed diameter): the current rendering reuses the goal's Purkinje gain
    // control. Least and median wall time against the pupil model, interleaved.
    let (w, h) = (1320, 736);
    let (lmsr, y, mask) = evening(w, h);
    let view = adapting_view();
    let mut out = vec![0u8; 3 * w * h];
    let mut rs = [Pupil::default(), Pupil::FixedDiameterMm(5.0)].map(|pupil| {
        Renderer::new(
            w,
            h,
            DisplayParams::default(),
            RenderSettings {
                pupil,
                ..RenderSettings::default()
            },
        )
        .unwrap()
    });
    let mut times = [Vec::new(), Vec::new()];
    for _ in 0..41 {
        for (k, r) in rs.iter_mut().enumerate() {
            let t0 = std::time::Instant::now();
            r.render(
                &lmsr,
                &y,
                &mask,
                &view,
                Some(1.0 / 30.0),
                Output::Rgb8(&mut out),
            )
            .unwrap();
            times[k].push(t0.elapsed().as_secs_f64() * 1e3);
        }
    }
    for (k, name) in ["pupil model", "fixed pupil"].into_iter().enumerate() {
        let t = &mut times[k];
        t.remove(0);
        t.sort_by(f64::total_cmp);
        println!(
            "render (durand, kappa) {} 1 thread ({name}): least {:.2} ms, median {:.2} ms (wall, 40 frames)",
            Isa::detect(),
            t[0],
            t[20]
        );
    }
}

#[test]
#[ignore = "timing; run with --ignored --nocapture (criterion: cargo bench --bench model)"]
fn speed_on_a_1320x736_frame_all_threads() {
    // The least wall time of many frames: interference from other processes only adds time,
    // so the minimum is the figure a quiet machine gives. Each thread count runs with the Y
    // plane and with Y computed from L and M (`Luminance::FromLm`), interleaved frame by frame
    // so that both see the same machine load.
    let (w, h) = (1320, 736);
    let (lmsr, y, mask) = evening(w, h);
    let view = adapting_view();
    let mut out = vec![0u8; 3 * w * h];
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let weights = crate::color::PhotopicWeights::default();
    for t in [1, threads] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(t)
            .build()
            .unwrap();
        let settings = RenderSettings {
            threads: t,
            ..RenderSettings::default()
        };
        let mut r = Renderer::new(w, h, DisplayParams::default(), settings).unwrap();
        let mut times = [Vec::new(), Vec::new()];
        for _ in 0..61 {
            for (k, lum) in [Luminance::Plane(&y), Luminance::FromLm(weights)]
                .into_iter()
                .enumerate()
            {
                let t0 = std::time::Instant::now();
                pool.install(|| {
                    r.render_with(
                        &lmsr,
                        lum,
                        &mask,
                        &view,
                        Some(1.0 / 30.0),
                        Output::Rgb8(&mut out),
                    )
                })
                .unwrap();
                times[k].push(t0.elapsed().as_secs_f64() * 1e3);
            }
        }
        for (k, name) in ["Y plane", "Y from L, M"].into_iter().enumerate() {
            let times = &mut times[k];
            times.remove(0);
            times.sort_by(f64::total_cmp);
            println!(
                "render (durand, kappa) {} threads {t} ({name}): least {:.2} ms, median {:.2} ms (wall, 60 frames)",
                Isa::detect(),
                times[0],
                times[30]
            );
        }
    }
}

/// A uniform field's goal (model.md 6: the field over sqrt(rho)).
fn uniform_goal(y: f32, r: f32) -> Thresholds {
    Thresholds {
        cones: f64::from(y) / 40.0,
        rods: f64::from(r) / 40.0,
    }
}

#[test]
fn night_colours_are_gamut_mapped_keeping_hue_and_luminance() {
    // A grey under candle light (L up, S down against D65) at mesopic and scotopic levels,
    // viewer adapted to it. The rod term (Appendix 1) is far outside the display gamut (its
    // red is negative: module `kernel`, docs/model.md "Night colours"); per-channel clipping
    // would show it as a saturated cyan of higher luminance. The gamut mapping moves it toward
    // its own grey: no channel below 0, the luminance and the hue direction kept.
    let tint = [1.35f32, 0.85, 0.3];
    let d = DisplayModel::new(DisplayParams::default()).unwrap();
    let yw = d.luminance_row();
    for lum in [1e-3f32, 1e-2, 0.1, 1.0] {
        let lms: [f32; 3] = std::array::from_fn(|c| D65[c] * tint[c] * lum);
        let y = 0.689903 * lms[0] + 0.348322 * lms[1];
        // Scotopic luminance of candle light relative to its photopic: about 1.4 (a
        // 1900 K source; D65 is 2.465).
        let r = 1.4 * y;
        let goal = uniform_goal(y, r);
        let r1 = Renderer::new(1, 1, DisplayParams::default(), RenderSettings::default()).unwrap();
        let k = r1
            .kernel(&View::adapted(goal), d.reference_gains())
            .unwrap();
        let o = k.pixel([lms[0], lms[1], lms[2], r], y);
        let c = o.hdr;
        let yc = yw[0] * c[0] + yw[1] * c[1] + yw[2] * c[2];
        let m = kernel::gamut_map(c, yw, false);
        let ym = yw[0] * m[0] + yw[1] * m[1] + yw[2] * m[2];
        // What per-channel clipping of negatives gives instead: its luminance.
        let clip = c.map(|v| v.max(0.0));
        let y_clip = yw[0] * clip[0] + yw[1] * clip[1] + yw[2] * clip[2];
        println!(
            "candle grey {lum} cd/m^2: hdr / Y = ({:.3}, {:.3}, {:.3}), mapped ({:.3}, {:.3}, {:.3}); clipping would make Y x{:.2}",
            c[0] / yc,
            c[1] / yc,
            c[2] / yc,
            m[0] / ym,
            m[1] / ym,
            m[2] / ym,
            y_clip / yc
        );
        assert!(m.iter().all(|&v| v >= -1e-6 * yc), "{m:?}");
        assert!((ym / yc - 1.0).abs() < 1e-4, "luminance {ym} vs {yc}");
        // Same hue: the mapped colour lies on the segment from grey to the original.
        let t = (m[0] - ym) / (c[0] - yc);
        for ch in 0..3 {
            let want = yc + t * (c[ch] - yc);
            assert!((m[ch] - want).abs() < 1e-4 * yc, "{ch}: {m:?} {c:?}");
        }
        assert!((0.0..=1.0).contains(&t));
        if lum <= 0.1 {
            // Where the rods dominate the term is out of gamut: the mapping acts.
            assert!(c.iter().any(|&v| v < 0.0), "{lum}: {c:?}");
            assert!(t < 1.0);
        }
    }
}

#[test]
fn gamut_map_known_answers() {
    // Luminance weights (0.25, 0.5, 0.25) keep the arithmetic exact.
    let yw = [0.25f32, 0.5, 0.25];
    // In gamut: unchanged.
    assert_eq!(
        kernel::gamut_map([0.2, 0.4, 0.6], yw, true),
        [0.2, 0.4, 0.6]
    );
    // (-0.2, 0.6, 0.6): Y = 0.4, t = 0.4 / 0.6 = 2/3: (0, 0.533, 0.533).
    let m = kernel::gamut_map([-0.2, 0.6, 0.6], yw, true);
    for (g, w) in m
        .iter()
        .zip([0.0, 0.4 + 0.2 * 2.0 / 3.0, 0.4 + 0.2 * 2.0 / 3.0])
    {
        assert!((g - w).abs() < 1e-6, "{m:?}");
    }
    // (1.4, 0.6, 0.2): Y = 0.7, upper t = 0.3 / 0.7: R = 1 exactly.
    let m = kernel::gamut_map([1.4, 0.6, 0.2], yw, true);
    assert!(
        (m[0] - 1.0).abs() < 1e-6 && m[1] < 1.0 && m[2] > 0.2,
        "{m:?}"
    );
    // Linear output keeps values above 1.
    assert_eq!(
        kernel::gamut_map([1.4, 0.6, 0.2], yw, false),
        [1.4, 0.6, 0.2]
    );
    // Y >= 1: white; Y <= 0: black.
    assert_eq!(kernel::gamut_map([3.0, 1.0, 1.0], yw, true), [1.5; 3]);
    assert_eq!(kernel::gamut_map([-1.0, 0.0, 1.0], yw, true), [0.0; 3]);
}

/// A small deterministic generator for the random-input tests.
struct Lcg(u64);

impl Lcg {
    fn unit(&mut self) -> f32 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 40) as f32 / (1u64 << 24) as f32
    }
    /// Log-uniform over 1e-6..1e4, with a few zeros, negatives and NaNs.
    fn value(&mut self) -> f32 {
        let u = self.unit();
        if u < 0.02 {
            0.0
        } else if u < 0.04 {
            -self.unit() * 0.01
        } else if u < 0.045 {
            f32::NAN
        } else {
            10f32.powf(-6.0 + 10.0 * self.unit())
        }
    }
}

#[test]
fn vector_kernels_match_the_per_pixel_reference_on_random_inputs() {
    // Tolerance: 2e-4 relative (plus 1e-7 of the pixel's scale absolute) on hdr, lum and post;
    // 2e-4 on log10. The approximations (rsqrt, one-division s-) differ from the reference's
    // by about 1e-5; near a threshold the taper's slope magnifies that, hence 2e-4.
    let mut rng = Lcg(17);
    let mut worst = 0.0f64;
    let w = 16 * 9 + 7; // a padded tail block too
    let mut lms_r_y: [Vec<f32>; 5] = std::array::from_fn(|_| vec![0.0; w]);
    let mut mask = vec![0u8; w];
    let d = DisplayModel::new(DisplayParams::default()).unwrap();
    let mut checked = 0;
    for case in 0..48 {
        for i in 0..w {
            // Coloured pixels around a grey of luminance lum (correlated channels, as real
            // scenes have), a few independent ones.
            let lum = rng.value();
            let tint: [f32; 4] = std::array::from_fn(|_| 0.5 + rng.unit());
            for c in 0..3 {
                lms_r_y[c][i] = if i % 13 == 0 {
                    rng.value()
                } else {
                    D65[c] * tint[c] * lum
                };
            }
            lms_r_y[3][i] = 2.465 * lum * tint[3];
            lms_r_y[4][i] = 0.689903 * lms_r_y[0][i] + 0.348322 * lms_r_y[1][i];
            mask[i] = u8::from(rng.unit() < 0.03) * 8;
        }
        let mode = [Mode::Full, Mode::Photopic, Mode::Scotopic][case % 3];
        let purkinje = PurkinjeParams {
            rod_saturation: if case % 4 == 3 {
                crate::model::purkinje::RodSaturation::None
            } else {
                crate::model::purkinje::RodSaturation::default()
            },
            gain_exponent: if case % 5 == 4 { -0.45 } else { -0.5 },
            ..PurkinjeParams::default()
        };
        let goal = Thresholds {
            cones: 10f64.powf(-4.0 + 6.0 * f64::from(rng.unit())),
            rods: 10f64.powf(-5.0 + 4.0 * f64::from(rng.unit())),
        };
        let now = if case % 2 == 0 {
            goal
        } else if case % 6 == 3 {
            // A viewer coming into the light (thresholds below the goal's): lanes whose rods
            // only the current rendering sees, where the kernels compute the shared gain
            // control for it alone.
            Thresholds {
                cones: goal.cones * 10f64.powf(-0.5 - f64::from(rng.unit())),
                rods: goal.rods * 10f64.powf(-1.0 - f64::from(rng.unit())),
            }
        } else {
            Thresholds {
                cones: goal.cones * 10f64.powf(f64::from(rng.unit()) * 2.0 - 0.5),
                rods: goal.rods * 10f64.powf(f64::from(rng.unit()) * 2.0 - 0.5),
            }
        };
        let settings = RenderSettings {
            mode,
            purkinje,
            // A fixed pupil in some cases (the other gain-control constants).
            pupil: if case % 6 == 1 {
                Pupil::FixedDiameterMm(5.0)
            } else {
                Pupil::default()
            },
            ..RenderSettings::default()
        };
        let r = Renderer::new(w, 1, DisplayParams::default(), settings).unwrap();
        let k = r.kernel(&View { now, goal }, d.reference_gains()).unwrap();
        let fr = kernel::Frame::new(&k);
        let inp = kernel::RowIn {
            lmsry: [
                &lms_r_y[0],
                &lms_r_y[1],
                &lms_r_y[2],
                &lms_r_y[3],
                &lms_r_y[4],
            ],
            mask: &mask,
            // Every fifth case computes Y from L and M in the kernels instead.
            yw: (case % 5 == 2).then_some([0.689903, 0.348322]),
        };
        let run = |isa: Isa| {
            let mut b: [Vec<f32>; 6] = std::array::from_fn(|_| vec![0.0; w]);
            let [r0, r1, r2, lum, log, post] = &mut b;
            let acc = kernel::full_row(
                isa,
                &k,
                &fr,
                inp,
                &mut kernel::RowOut {
                    rgb: [r0, r1, r2],
                    lum,
                    log,
                    post,
                },
            );
            let mut samples = vec![0.0; w];
            kernel::log_row(isa, &k, &fr, inp, &mut samples);
            (b, acc, samples)
        };
        let (want, want_acc, want_log) = run(Isa::Scalar);
        for isa in Isa::all_supported().filter(|&i| i != Isa::Scalar) {
            let (got, acc, log) = run(isa);
            let mut log_mismatch = 0;
            for i in 0..w {
                let scale = 1e-7 * (lms_r_y[4][i].abs() + lms_r_y[3][i].abs()).max(1e-12);
                for (p, name) in [(0, "r"), (1, "g"), (2, "b"), (3, "lum"), (5, "post")] {
                    let (g, e) = (got[p][i], want[p][i]);
                    let tol = if p == 5 {
                        2e-4 * e.abs() + 1e-6
                    } else {
                        2e-4 * e.abs() + scale
                    };
                    // The worst error in units of the tolerance's relative part (for the
                    // perf log: how close the approximations come to it).
                    if e.abs() > 1e3 * scale && g.is_finite() {
                        worst = worst.max(f64::from((g - e).abs() / e.abs()));
                    }
                    assert!(
                        (g - e).abs() <= tol || (g.is_nan() && e.is_nan()),
                        "case {case} {isa} {mode:?} px {i} {name}: {g} vs {e} (inputs {:?})",
                        lms_r_y.iter().map(|p| p[i]).collect::<Vec<_>>()
                    );
                }
                let (g, e) = (got[4][i], want[4][i]);
                if g.is_finite() != e.is_finite() {
                    // Only at the edge of visibility: a luminance within rounding of 0.
                    assert!(
                        got[3][i].abs().max(want[3][i].abs()) <= scale,
                        "case {case} px {i}"
                    );
                    log_mismatch += 1;
                } else if g.is_finite() {
                    assert!(
                        (g - e).abs() < 2e-4,
                        "case {case} {isa} px {i} log: {g} vs {e}"
                    );
                }
                // Pass 1's samples are the same numbers as pass 2's log.
                assert_eq!(log[i].to_bits(), g.to_bits(), "case {case} {isa} px {i}");
                let _ = want_log[i];
                checked += 1;
            }
            assert!(acc.visible.abs_diff(want_acc.visible) <= log_mismatch);
            assert!(
                (acc.kappa_sum - want_acc.kappa_sum).abs() <= 1e-3 * want_acc.kappa_sum.max(1.0),
                "{acc:?} vs {want_acc:?}"
            );
        }
    }
    println!("vector kernels vs reference: worst relative error {worst:.2e} (hdr, lum, post)");
    assert!(checked > 0 || Isa::detect() == Isa::Scalar);
}

#[test]
fn both_renderings_take_the_pupil_of_the_scene_in_view() {
    // A light-adapted viewer who has just walked into the dark (goal thresholds 1000x below
    // the current ones): the pupil is the one for the dark scene, wide open, in both
    // renderings, not the small one of the state the retina is still in (docs/model.md,
    // "Pupil").
    let d = DisplayModel::new(DisplayParams::default()).unwrap();
    let settings = RenderSettings::default();
    let rho = settings.scaling.rho;
    let r = Renderer::new(16, 1, DisplayParams::default(), settings).unwrap();
    let goal = Thresholds {
        cones: 1e-3,
        rods: 1e-4,
    };
    let now = Thresholds {
        cones: 1.0,
        rods: 0.1,
    };
    let k = r.kernel(&View { now, goal }, d.reference_gains()).unwrap();
    let n = k.now.expect("the viewer is adapting");
    let want = Pupil::default().area_mm2(goal.cones, rho) as f32;
    let retina = Pupil::default().area_mm2(now.cones, rho) as f32;
    assert_eq!(k.purkinje.area, want);
    assert!(want > 2.0 * retina, "{want} mm^2 vs {retina} mm^2");
    // The rod term of the current rendering is the goal's: for a grey the rods see fully in
    // both renderings (R at 1000x the current rod threshold) and the cones see in neither,
    // the two luminances, hence kappa, are equal (the same shift, the same tapers of 1).
    let y = 1e-3f32;
    let lmsr = [D65[0] * y, D65[1] * y, D65[2] * y, 1000.0 * now.rods as f32];
    let o = k.pixel(lmsr, 1e-9);
    assert!((o.kappa - 1.0).abs() < 1e-6 && o.lum > 0.0, "{o:?}");
    let _ = n;
}

#[test]
fn avx2_row_bodies_give_the_block_kernels_bits() {
    // The AVX2 row (a body compiled per block's sides) against the block kernel on every
    // block: the same bits, the same counts. Blocks of nearly uniform luminance at levels spread over the
    // thresholds, so that every side of every taper (below, inside, above, s+ firing) occurs
    // for both renderings; the rods at their own level per block.
    if !Isa::Avx2.is_supported() {
        return;
    }
    let mut rng = Lcg(29);
    // A row with a moved-back last block, one of whole blocks, one of a block and a pixel.
    for w in [16 * 40 + 5, 16 * 40, 17] {
        let mut p: [Vec<f32>; 5] = std::array::from_fn(|_| vec![0.0; w]);
        let mut mask = vec![0u8; w];
        let d = DisplayModel::new(DisplayParams::default()).unwrap();
        for case in 0..60 {
            let goal = Thresholds {
                cones: 10f64.powf(-3.0 + 4.0 * f64::from(rng.unit())),
                rods: 10f64.powf(-4.0 + 3.0 * f64::from(rng.unit())),
            };
            let now = match case % 3 {
                0 => goal,
                // Every fifth case a viewer coming into the light (thresholds below the goal's):
                // blocks whose rods only the current rendering sees, where the bodies compute
                // the shared gain control for it alone.
                _ if case % 5 == 3 => Thresholds {
                    cones: goal.cones * 10f64.powf(-0.5 - f64::from(rng.unit())),
                    rods: goal.rods * 10f64.powf(-1.0 - f64::from(rng.unit())),
                },
                _ => Thresholds {
                    cones: goal.cones * 10f64.powf(f64::from(rng.unit()) * 2.0 - 0.5),
                    rods: goal.rods * 10f64.powf(f64::from(rng.unit()) * 2.0 - 0.5),
                },
            };
            for b in 0..w.div_ceil(16) {
                // Per block: a level around the cone thresholds and one for the rods, a spread
                // within the block of 0, 1% or a factor 3.
                let lum = (goal.cones * 10f64.powf(f64::from(rng.unit()) * 6.0 - 3.0)) as f32;
                let rod = (goal.rods * 10f64.powf(f64::from(rng.unit()) * 6.0 - 3.0)) as f32;
                let spread = [0.0, 0.01, 2.0][(rng.unit() * 3.0) as usize % 3];
                let masked = rng.unit() < 0.2;
                for i in b * 16..((b + 1) * 16).min(w) {
                    let v = 1.0 + spread * rng.unit();
                    let tint: [f32; 3] = std::array::from_fn(|_| 0.8 + 0.4 * rng.unit());
                    for c in 0..3 {
                        p[c][i] = D65[c] * tint[c] * lum * v;
                    }
                    p[3][i] = rod * (1.0 + spread * rng.unit());
                    p[4][i] = 0.689903 * p[0][i] + 0.348322 * p[1][i];
                    mask[i] = u8::from(masked && rng.unit() < 0.1);
                }
            }
            let settings = RenderSettings {
                pupil: if case % 5 == 1 {
                    Pupil::FixedDiameterMm(5.0)
                } else {
                    Pupil::default()
                },
                ..RenderSettings::default()
            };
            let r = Renderer::new(w, 1, DisplayParams::default(), settings).unwrap();
            let k = r.kernel(&View { now, goal }, d.reference_gains()).unwrap();
            let fr = kernel::Frame::new(&k);
            let inp = kernel::RowIn {
                lmsry: [&p[0], &p[1], &p[2], &p[3], &p[4]],
                mask: &mask,
                yw: (case % 2 == 1).then_some([0.689903, 0.348322]),
            };
            let run = |blocks: bool| {
                let mut b: [Vec<f32>; 6] = std::array::from_fn(|_| vec![0.0; w]);
                let [r0, r1, r2, lum, log, post] = &mut b;
                let mut out = kernel::RowOut {
                    rgb: [r0, r1, r2],
                    lum,
                    log,
                    post,
                };
                let acc = if blocks {
                    kernel::full_row_blocks(Isa::Avx2, &fr, inp, &mut out)
                } else {
                    kernel::full_row(Isa::Avx2, &k, &fr, inp, &mut out)
                };
                (b, acc)
            };
            let (want, want_acc) = run(true);
            let (got, acc) = run(false);
            for (q, (g, e)) in got.iter().zip(&want).enumerate() {
                for i in 0..w {
                    assert_eq!(
                        g[i].to_bits(),
                        e[i].to_bits(),
                        "case {case} output {q} px {i}: {} vs {}",
                        g[i],
                        e[i]
                    );
                }
            }
            // The AVX2 row counts its last, overlapping block's new lanes in other lanes of its
            // per-lane f32 sums: the kappa sum may differ by rounding.
            assert_eq!(acc.visible, want_acc.visible, "case {case}");
            assert!(
                (acc.kappa_sum - want_acc.kappa_sum).abs() <= 1e-6 * want_acc.kappa_sum.abs(),
                "case {case}: {acc:?} vs {want_acc:?}"
            );
        }
    }
}

#[test]
// (The 512-bit row is x86_64 only.)
#[cfg(target_arch = "x86_64")]
fn avx512_row_gives_the_avx2_kernels_bits() {
    // The 512-bit row (`kernel/avx512.rs`) against the AVX2 block kernel on every block, on
    // the blocks of `avx2_row_bodies_give_the_block_kernels_bits`: the same bits and counts
    // (it takes the AVX2 estimates), so pass 1's samples stay pass 2's numbers; and the
    // 8-bit frames equal the AVX2 path's. Rows with a moved-back last block, of whole
    // blocks, of a block and a pixel; every side of every taper and `s+` occur (counted).
    if !Isa::Avx512.is_supported() {
        return;
    }
    let mut rng = Lcg(31);
    // Per taper (goal cones, goal rods, current cones, current rods): blocks below, above,
    // across; and blocks where some `s+` fires.
    let mut sides = [[0usize; 3]; 4];
    let mut plus = 0usize;
    for w in [16 * 40 + 5, 16 * 40, 17] {
        let mut p: [Vec<f32>; 5] = std::array::from_fn(|_| vec![0.0; w]);
        let mut mask = vec![0u8; w];
        let d = DisplayModel::new(DisplayParams::default()).unwrap();
        for case in 0..60 {
            let goal = Thresholds {
                cones: 10f64.powf(-3.0 + 4.0 * f64::from(rng.unit())),
                rods: 10f64.powf(-4.0 + 3.0 * f64::from(rng.unit())),
            };
            let now = match case % 3 {
                0 => goal,
                _ if case % 5 == 3 => Thresholds {
                    cones: goal.cones * 10f64.powf(-0.5 - f64::from(rng.unit())),
                    rods: goal.rods * 10f64.powf(-1.0 - f64::from(rng.unit())),
                },
                _ => Thresholds {
                    cones: goal.cones * 10f64.powf(f64::from(rng.unit()) * 2.0 - 0.5),
                    rods: goal.rods * 10f64.powf(f64::from(rng.unit()) * 2.0 - 0.5),
                },
            };
            for b in 0..w.div_ceil(16) {
                let lum = (goal.cones * 10f64.powf(f64::from(rng.unit()) * 6.0 - 3.0)) as f32;
                let rod = (goal.rods * 10f64.powf(f64::from(rng.unit()) * 6.0 - 3.0)) as f32;
                let spread = [0.0, 0.01, 2.0][(rng.unit() * 3.0) as usize % 3];
                let masked = rng.unit() < 0.2;
                for i in b * 16..((b + 1) * 16).min(w) {
                    let v = 1.0 + spread * rng.unit();
                    let tint: [f32; 3] = std::array::from_fn(|_| 0.8 + 0.4 * rng.unit());
                    for c in 0..3 {
                        p[c][i] = D65[c] * tint[c] * lum * v;
                    }
                    p[3][i] = rod * (1.0 + spread * rng.unit());
                    p[4][i] = 0.689903 * p[0][i] + 0.348322 * p[1][i];
                    mask[i] = u8::from(masked && rng.unit() < 0.1);
                }
            }
            let settings = RenderSettings {
                pupil: if case % 5 == 1 {
                    Pupil::FixedDiameterMm(5.0)
                } else {
                    Pupil::default()
                },
                ..RenderSettings::default()
            };
            let r = Renderer::new(w, 1, DisplayParams::default(), settings).unwrap();
            let k = r.kernel(&View { now, goal }, d.reference_gains()).unwrap();
            let fr = kernel::Frame::new(&k);
            let inp = kernel::RowIn {
                lmsry: [&p[0], &p[1], &p[2], &p[3], &p[4]],
                mask: &mask,
                yw: (case % 2 == 1).then_some([0.689903, 0.348322]),
            };
            // The blocks' sides as the row decides them (whole blocks, then the last moved
            // back).
            let n = k.now.unwrap_or(k.goal);
            let tapers = [
                (k.goal.cones, 4),
                (k.goal.rods, 3),
                (n.cones, 4),
                (n.rods, 3),
            ];
            for b in 0..w.div_ceil(16) {
                let x = (16 * b).min(w - 16);
                for (j, (s, q)) in tapers.iter().enumerate() {
                    let v = &p[*q][x..x + 16];
                    let side = if v.iter().all(|&v| v >= s.t1) {
                        1
                    } else if v.iter().all(|&v| v <= s.t0 || v.is_nan()) {
                        0
                    } else {
                        2
                    };
                    sides[j][side] += 1;
                }
                plus += usize::from(
                    p[4][x..x + 16]
                        .iter()
                        .any(|&v| v >= k.goal.cones.t2 || v >= n.cones.t2),
                );
            }
            let run = |isa: Isa, blocks: bool| {
                let mut b: [Vec<f32>; 6] = std::array::from_fn(|_| vec![0.0; w]);
                let [r0, r1, r2, lum, log, post] = &mut b;
                let mut out = kernel::RowOut {
                    rgb: [r0, r1, r2],
                    lum,
                    log,
                    post,
                };
                let acc = if blocks {
                    kernel::full_row_blocks(isa, &fr, inp, &mut out)
                } else {
                    kernel::full_row(isa, &k, &fr, inp, &mut out)
                };
                (b, acc)
            };
            let (want, want_acc) = run(Isa::Avx2, true);
            let (got, acc) = run(Isa::Avx512, false);
            for (q, (g, e)) in got.iter().zip(&want).enumerate() {
                for i in 0..w {
                    assert_eq!(
                        g[i].to_bits(),
                        e[i].to_bits(),
                        "case {case} w {w} output {q} px {i}: {} vs {}",
                        g[i],
                        e[i]
                    );
                }
            }
            assert_eq!(acc.visible, want_acc.visible, "case {case}");
            // The same per-lane sums as the AVX2 row's.
            let (_, row_acc) = run(Isa::Avx2, false);
            assert_eq!(acc, row_acc, "case {case} w {w}");
            // And the 512-bit row took the row.
            let mut b: [Vec<f32>; 6] = std::array::from_fn(|_| vec![0.0; w]);
            let [r0, r1, r2, lum, log, post] = &mut b;
            let mut out = kernel::RowOut {
                rgb: [r0, r1, r2],
                lum,
                log,
                post,
            };
            // SAFETY: the CPU has AVX-512 (checked above).
            assert!(unsafe { kernel::avx512::takes(&fr, &inp, &mut out) });
        }
    }
    println!("avx512 row: block sides (below, above, across) {sides:?}, s+ blocks {plus}");
    for (j, s) in sides.iter().enumerate() {
        // The goal's cones have no separate "below" body (their taper is computed).
        let need = if j % 2 == 0 { &s[1..] } else { &s[..] };
        assert!(need.iter().all(|&c| c > 0), "taper {j}: {s:?}");
    }
    assert!(plus > 0);
    // The 8-bit frames of the AVX2 path and the 512-bit one, adapting and adapted.
    let (w, h) = (645, 23);
    let (lmsr, y, mask) = evening(w, h);
    let mut worst = 0u8;
    for view in [adapting_view(), View::adapted(adapting_view().goal)] {
        let frames: Vec<Vec<u8>> = [Isa::Avx2, Isa::Avx512]
            .iter()
            .map(|&isa| {
                let mut r =
                    Renderer::new(w, h, DisplayParams::default(), RenderSettings::default())
                        .unwrap();
                r.set_isa(isa).unwrap();
                let mut o = vec![0u8; 3 * w * h];
                r.render(&lmsr, &y, &mask, &view, None, Output::Rgb8(&mut o))
                    .unwrap();
                o
            })
            .collect();
        for (a, b) in frames[0].iter().zip(&frames[1]) {
            worst = worst.max(a.abs_diff(*b));
        }
    }
    println!("avx512 vs avx2 8-bit codes: worst difference {worst}");
    // The same numbers, so the same codes (not only within one code).
    assert_eq!(worst, 0);
}

#[test]
fn vector_kernels_match_the_reference_at_the_ends_of_the_tapers() {
    // Whole blocks (16 lanes) at the ends of the `s-` tapers, where the vector kernels' block
    // skips decide: rods all just above t0 of both renderings (every lane's taper underflows
    // to 0, so the rod term is computed and weighted by 0), at and below t0, just below t1, at
    // and above t1, across the taper, with NaN and infinite lanes; the same for the cones'
    // Y against the current rendering's cone thresholds.
    let d = DisplayModel::new(DisplayParams::default()).unwrap();
    let view = adapting_view();
    let w = 16 * 14;
    let r = Renderer::new(w, 1, DisplayParams::default(), RenderSettings::default()).unwrap();
    let k = r.kernel(&view, d.reference_gains()).unwrap();
    let fr = kernel::Frame::new(&k);
    let now = k.now.expect("the viewer is adapting");
    let (gr, nr, nc) = (k.goal.rods, now.rods, now.cones);
    // Per block: the rod value of lane i (Y follows at 1 / 2.465 unless the block sets Y).
    let lane = |b: usize, i: usize| -> (f32, Option<f32>) {
        let u = i as f32 / 16.0;
        match b {
            0 => (gr.t0 * (1.0 + 1e-6 * (i as f32 + 1.0)), None),
            1 => (nr.t0 * (1.0 + 1e-6 * (i as f32 + 1.0)), None),
            2 => (gr.t0 * (1.0 - 0.01 * u), None),
            3 => (nr.t1 * (1.0 - 1e-5 * (i as f32 + 1.0)), None),
            4 => (nr.t1 * (1.0 + u), None),
            5 => (gr.t0 + (nr.t1 - gr.t0) * u, None),
            6 => ([f32::NAN, f32::INFINITY, 0.0, -1.0][i % 4], None),
            7 => (
                gr.t1 * (1.0 + u),
                Some(nc.t0 * (1.0 + 1e-6 * (i as f32 + 1.0))),
            ),
            8 => (gr.t1, Some(nc.t0 * (1.0 - 0.01 * u))),
            9 => (gr.t1, Some(nc.t1 * (1.0 - 1e-5 * (i as f32 + 1.0)))),
            10 => (gr.t1, Some(nc.t0 + (nc.t1 - nc.t0) * u)),
            11 => (gr.t1, Some([f32::NAN, f32::INFINITY, nc.t0, nc.t1][i % 4])),
            12 => (nr.t0, Some(nc.t0)),
            _ => (nr.t1, Some(nc.t1)),
        }
    };
    let mut p: [Vec<f32>; 5] = std::array::from_fn(|_| vec![0.0; w]);
    for x in 0..w {
        let (rv, yv) = lane(x / 16, x % 16);
        let y = yv.unwrap_or(rv / 2.465);
        // L and M of a D65 grey of luminance y (Y = 0.689903 L + 0.348322 M), S likewise.
        let s = y / (0.689903 * D65[0] + 0.348322 * D65[1]);
        for c in 0..3 {
            p[c][x] = D65[c] * s;
        }
        p[3][x] = rv;
        p[4][x] = 0.689903 * p[0][x] + 0.348322 * p[1][x];
    }
    let mask = vec![0u8; w];
    let inp = kernel::RowIn {
        lmsry: [&p[0], &p[1], &p[2], &p[3], &p[4]],
        mask: &mask,
        yw: None,
    };
    let run = |isa: Isa| {
        let mut b: [Vec<f32>; 6] = std::array::from_fn(|_| vec![0.0; w]);
        let [r0, r1, r2, lum, log, post] = &mut b;
        let acc = kernel::full_row(
            isa,
            &k,
            &fr,
            inp,
            &mut kernel::RowOut {
                rgb: [r0, r1, r2],
                lum,
                log,
                post,
            },
        );
        (b, acc)
    };
    let (want, want_acc) = run(Isa::Scalar);
    for isa in Isa::all_supported().filter(|&i| i != Isa::Scalar) {
        let (got, acc) = run(isa);
        for x in 0..w {
            let scale = 1e-7 * (p[4][x].abs() + p[3][x].abs()).max(1e-12);
            // A NaN or infinite input lane has no defined rendering (the merge never gives
            // one): only its log must keep it out of the statistics, as the reference's does.
            // Its values differ between instruction sets (an infinity through NEON's and
            // x86's reciprocal estimates gives inf on one, NaN on the other).
            let finite_input = p[3][x].is_finite() && p[4][x].is_finite();
            for (q, name) in [(0, "r"), (1, "g"), (2, "b"), (3, "lum"), (5, "post")] {
                if !finite_input {
                    continue;
                }
                let (g, e) = (got[q][x], want[q][x]);
                let tol = 2e-4 * e.abs() + if q == 5 { 1e-6 } else { scale };
                assert!(
                    g == e || (g - e).abs() <= tol || (g.is_nan() && e.is_nan()),
                    "{isa} block {} lane {} {name}: {g} vs {e}",
                    x / 16,
                    x % 16
                );
            }
            let (g, e) = (got[4][x], want[4][x]);
            assert!(
                g == e || (g - e).abs() < 2e-4,
                "{isa} px {x} log: {g} vs {e}"
            );
        }
        assert_eq!(acc.visible, want_acc.visible, "{isa}");
        assert!((acc.kappa_sum - want_acc.kappa_sum).abs() <= 1e-3 * want_acc.kappa_sum.max(1.0));
    }
}

#[test]
fn vector_finish_and_slice_match_their_references() {
    // The final step: codes equal the reference's (the table index is the same number).
    let w = 203;
    let mut rng = Lcg(3);
    let enc = Encoder::new(Transfer::Srgb);
    // The encoder alone, on values that probe its clamps and every table threshold: each
    // ISA's codes equal `Encoder::encode` (which `encode.rs` tests against exact rounding).
    let mut vals: Vec<f32> = vec![
        f32::NAN,
        -f32::NAN,
        f32::INFINITY,
        f32::NEG_INFINITY,
        -0.0,
        0.0,
        1e-45,
        1e-39,
        -1.0,
        1.0,
        1.0000001,
        0.99999994,
        3.0,
    ];
    vals.extend((0..=20_000).map(|i| i as f32 / 20_000.0));
    vals.extend((0..4_000).map(|i| 10f32.powf(-8.0 + 8.0 * i as f32 / 4_000.0)));
    {
        let (table, shift, first) = enc.parts();
        for (i, &e) in table.iter().enumerate().skip(1) {
            let thr = e & 0x00ff_ffff;
            if thr < 1 << shift {
                let b = ((first + i as u32 - 1) << shift) + thr;
                vals.extend([b - 1, b, b + 1].map(f32::from_bits));
            }
        }
    }
    let n = vals.len() / 3;
    let lin: Vec<f32> = vals[..3 * n].to_vec();
    for isa in Isa::all_supported().filter(|&i| i != Isa::Scalar) {
        let mut got = vec![0u8; 3 * n];
        kernel::encode_rows(isa, &enc, &lin, &mut got);
        for x in 0..n {
            for ch in 0..3 {
                let v = lin[ch * n + x];
                assert_eq!(got[3 * x + ch], enc.encode(v), "{isa} {v:e}");
            }
        }
    }
    let rgb: [Vec<f32>; 3] =
        std::array::from_fn(|_| (0..w).map(|_| rng.unit() * 1.4 - 0.2).collect());
    let gains: Vec<f32> = (0..w).map(|_| rng.unit() * 2.0).collect();
    let post: Vec<f32> = (0..w).map(|_| rng.unit()).collect();
    let mask: Vec<u8> = (0..w).map(|i| u8::from(i % 17 == 0)).collect();
    let k = kernel::FinishK {
        dim: 0.9,
        yw: DisplayModel::new(DisplayParams::default())
            .unwrap()
            .luminance_row(),
    };
    let inp = kernel::FinishIn {
        gains: &gains,
        post: &post,
        rgb: [&rgb[0], &rgb[1], &rgb[2]],
        mask: &mask,
    };
    let mut lin = vec![0.0f32; 3 * w];
    let mut want = vec![0u8; 3 * w];
    let sat = kernel::finish_rgb8(Isa::Scalar, &k, inp, &enc, &mut lin, &mut want);
    assert_eq!(sat, 12);
    for isa in Isa::all_supported() {
        let mut got = vec![0u8; 3 * w];
        assert_eq!(
            kernel::finish_rgb8(isa, &k, inp, &enc, &mut lin, &mut got),
            12
        );
        assert_eq!(got, want, "{isa}");
    }

    // The Durand slice: every ISA's gains against the per-pixel trilinear reference.
    let (w, h) = (320, 180);
    let (lmsr, y, mask) = evening(w, h);
    let mut r = Renderer::new(w, h, DisplayParams::default(), RenderSettings::default()).unwrap();
    let mut out = vec![0u8; 3 * w * h];
    let view = adapting_view();
    r.render(&lmsr, &y, &mask, &view, None, Output::Rgb8(&mut out))
        .unwrap();
    let mut want_all = None;
    for isa in Isa::all_supported() {
        r.set_isa(isa).unwrap();
        let mut o = vec![0u8; 3 * w * h];
        r.render(&lmsr, &y, &mask, &view, None, Output::Rgb8(&mut o))
            .unwrap();
        match &want_all {
            None => want_all = Some(o),
            Some(wa) => {
                // The whole frame: at most one code apart from the scalar references, rarely.
                let diff = o.iter().zip(wa).filter(|(a, b)| a != b).count();
                println!(
                    "{isa} frame vs scalar references: {diff} of {} codes differ ({:.3}%)",
                    o.len(),
                    100.0 * diff as f64 / o.len() as f64
                );
                assert!(o.iter().zip(wa).all(|(a, b)| a.abs_diff(*b) <= 1), "{isa}");
                assert!(diff * 100 < o.len(), "{isa}: {diff} of {} differ", o.len());
            }
        }
    }
}

#[test]
fn luminance_from_lm_renders_what_the_y_plane_does() {
    // The evening scene's Y plane is `0.689903 L + 0.348322 M` in f32, the same expression the
    // kernels evaluate: the frames must be identical, for every ISA, adapted and adapting.
    let (w, h) = (203, 61);
    let (lmsr, y, mask) = evening(w, h);
    let weights = crate::color::PhotopicWeights::default();
    for isa in Isa::all_supported() {
        for view in [adapting_view(), View::adapted(adapting_view().goal)] {
            let mut r =
                Renderer::new(w, h, DisplayParams::default(), RenderSettings::default()).unwrap();
            r.set_isa(isa).unwrap();
            let mut a = vec![0u8; 3 * w * h];
            let mut b = vec![0u8; 3 * w * h];
            let ra = r
                .render(&lmsr, &y, &mask, &view, None, Output::Rgb8(&mut a))
                .unwrap();
            let rb = r
                .render_with(
                    &lmsr,
                    Luminance::FromLm(weights),
                    &mask,
                    &view,
                    None,
                    Output::Rgb8(&mut b),
                )
                .unwrap();
            assert_eq!(ra, rb, "{isa}");
            assert!(a == b, "{isa}: frames differ");
        }
    }
    // Non-finite weights are an error, not a frame of NaN.
    let mut r = Renderer::new(w, h, DisplayParams::default(), RenderSettings::default()).unwrap();
    let mut out = vec![0u8; 3 * w * h];
    let bad = crate::color::PhotopicWeights {
        l: f32::NAN,
        m: 0.3,
    };
    assert!(r
        .render_with(
            &lmsr,
            Luminance::FromLm(bad),
            &mask,
            &adapting_view(),
            None,
            Output::Rgb8(&mut out)
        )
        .is_err());
}

/// Drives a fused pass by hand over the planes: every row of every band, in order.
fn fused_rows(
    r: &mut Renderer,
    lmsr: &Rgbp<f32>,
    mask: &Plane<u8>,
    view: &View,
    rows_per_band: usize,
    out: &mut [u8],
) -> (kernel::RowAcc, ToneStats) {
    let (w, h) = (lmsr.width(), lmsr.height());
    let weights = crate::color::PhotopicWeights::default();
    let (rows, mut parts) = r
        .begin_rows(view, weights, rows_per_band)
        .unwrap()
        .expect("the renderer has analysed a frame");
    assert_eq!(parts.len(), h.div_ceil(rows_per_band));
    for yy in 0..h {
        let band = &mut parts[yy / rows_per_band];
        let px = yy * w..(yy + 1) * w;
        let planes = std::array::from_fn(|c| &lmsr.planes[c].data()[px.clone()]);
        rows.row(
            band,
            yy,
            planes,
            &mask.data()[px.clone()],
            &mut out[3 * yy * w..3 * (yy + 1) * w],
        );
    }
    let mut acc = kernel::RowAcc::default();
    let mut stats = ToneStats::default();
    for p in &parts {
        acc.visible += p.acc.visible;
        acc.kappa_sum += p.acc.kappa_sum;
        stats.merge(&p.stats);
    }
    drop(parts);
    (acc, stats)
}

#[test]
fn the_fused_rows_render_the_two_pass_bytes_and_keep_pass_one_samples() {
    // With the same analysis (the two-pass render of the same frame and view just before),
    // the fused rows give the two-pass frame bit for bit, and the samples they keep for the
    // next analysis are pass 1's. Odd sizes and band heights, so bands and sample rows do not
    // line up with anything; every ISA; adapting (two renderings) and adapted.
    let (w, h) = (203, 61);
    let (lmsr, _, mask) = evening(w, h);
    let weights = crate::color::PhotopicWeights::default();
    for isa in Isa::all_supported() {
        for view in [adapting_view(), View::adapted(adapting_view().goal)] {
            // 4 threads: the renderer has row buffers for 16 bands of 4 rows.
            for rows_per_band in [4, 8, 61] {
                let settings = RenderSettings {
                    threads: 4,
                    ..RenderSettings::default()
                };
                let mut r = Renderer::new(w, h, DisplayParams::default(), settings).unwrap();
                r.set_isa(isa).unwrap();
                assert!(!r.rows_ready(), "no analysis before the first frame");
                let mut want = vec![0u8; 3 * w * h];
                let rep = r
                    .render_with(
                        &lmsr,
                        Luminance::FromLm(weights),
                        &mask,
                        &view,
                        None,
                        Output::Rgb8(&mut want),
                    )
                    .unwrap();
                let pass1 = r.samples.clone();
                assert!(r.rows_ready());
                let mut got = vec![0u8; 3 * w * h];
                r.samples.iter_mut().for_each(|v| *v = f32::NAN);
                let (acc, _) = fused_rows(&mut r, &lmsr, &mask, &view, rows_per_band, &mut got);
                assert!(got == want, "{isa} {rows_per_band}: frames differ");
                assert_eq!(acc.visible, rep.visible_pixels, "{isa}");
                assert!(
                    (acc.kappa_sum / acc.visible as f64 - rep.kappa_mean).abs() < 1e-9,
                    "{isa}"
                );
                let same = pass1
                    .iter()
                    .zip(&r.samples)
                    .all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(same, "{isa} {rows_per_band}: samples differ from pass 1's");
            }
        }
    }
    // More bands than row buffers is an error; no fused pass before an analysis, nor ever
    // with grey world (its gains need the whole frame).
    let mut r = Renderer::new(w, h, DisplayParams::default(), RenderSettings::default()).unwrap();
    let mut out = vec![0u8; 3 * w * h];
    let view = adapting_view();
    r.render_with(
        &lmsr,
        Luminance::FromLm(weights),
        &mask,
        &view,
        None,
        Output::Rgb8(&mut out),
    )
    .unwrap();
    assert!(r.begin_rows(&view, weights, 8).is_err());
    let mut r = Renderer::new(w, h, DisplayParams::default(), RenderSettings::default()).unwrap();
    assert!(r
        .begin_rows(&adapting_view(), weights, 8)
        .unwrap()
        .is_none());
    let grey = RenderSettings {
        white_balance: WhiteBalanceParams {
            mode: WhiteBalance::GreyWorld,
            degree: 1.0,
        },
        ..RenderSettings::default()
    };
    let mut r = Renderer::new(w, h, DisplayParams::default(), grey).unwrap();
    let mut out = vec![0u8; 3 * w * h];
    r.render_with(
        &lmsr,
        Luminance::FromLm(weights),
        &mask,
        &adapting_view(),
        None,
        Output::Rgb8(&mut out),
    )
    .unwrap();
    assert!(!r.rows_ready());
    assert!(r
        .begin_rows(&adapting_view(), weights, 8)
        .unwrap()
        .is_none());
}
