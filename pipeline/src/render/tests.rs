//! Frame-level tests of the renderer: the video rule on a static scene while the viewer
//! adapts, the saturated-pixel mask, grey-world white balance, threads.

use super::*;
use crate::model::adaptation::{AdaptationParams, AdaptationState, Class, GoalHistogram};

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
    // The mesopic dimming: 1 at and above 3 cd/m^2 adapting, 10^-0.25 per decade below.
    let m = MesopicCompression::DIM_DEFAULT;
    assert_eq!(m.factor(1.0, 1600.0), 1.0);
    assert!((m.factor(0.3 / 40.0, 1600.0) - 10f64.powf(-0.25)).abs() < 1e-12);
}
