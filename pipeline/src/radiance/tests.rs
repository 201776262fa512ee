//! Tests of the radiance stage: a synthetic 1e5:1 bracket against its true radiance, the LUT
//! path against the linear one, the hat, the window, the fused LMSR pass and bad input.

use super::*;
use crate::cfa::Channel;
use crate::color::{ColorTransform, Mat4};
use crate::error::PipelineError;
use crate::frame::FrameMeta;
use crate::isa::Isa;
use crate::planes::{Plane, Rgbp};

/// 12-bit sensor: saturation DN after black subtraction.
const MAX12: u16 = 4095;

fn meta(sequence: u64, exposure_s: f64, analogue_gain: f64) -> FrameMeta {
    FrameMeta {
        sequence,
        timestamp_ns: sequence * 1_000_000,
        exposure_s,
        analogue_gain,
    }
}

/// Deterministic uniform numbers in [0, 1).
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// A scene: true relative radiance per channel and pixel.
struct Scene {
    w: usize,
    h: usize,
    e: [Vec<f64>; 4],
}

impl Scene {
    /// Log-uniform radiance over [1, 1e5] per channel, with a few black pixels (0) and a few
    /// far brighter than any exposure can hold (2e5 .. 1e7), different on every channel.
    fn spanning_1e5(w: usize, h: usize, seed: u64) -> Scene {
        let mut rng = Lcg(seed);
        let e = std::array::from_fn(|_| {
            (0..w * h)
                .map(|_| {
                    let u = rng.next();
                    if u < 0.03 {
                        0.0
                    } else if u < 0.08 {
                        2e5 * 50f64.powf(rng.next())
                    } else {
                        10f64.powf(5.0 * rng.next())
                    }
                })
                .collect()
        });
        Scene { w, h, e }
    }

    /// One exposure: sensor exposure `X = E t g`, clipped at saturation, through `curve` (DN of
    /// an unclipped X), rounded. No noise.
    fn expose(&self, t: f64, g: f64, curve: &dyn Fn(f64) -> f64) -> Rgbp<u16> {
        let mut f = Rgbp::new(self.w, self.h);
        for c in 0..4 {
            for (d, &e) in f.planes[c].data_mut().iter_mut().zip(&self.e[c]) {
                let x = (e * t * g).min(MAX12 as f64);
                *d = curve(x).round().min(MAX12 as f64) as u16;
            }
        }
        f
    }
}

/// The bracket of the 1e5:1 test: four exposures a factor 15 apart (one through gain 2), so the
/// DN range 100..3995 of one frame (a ratio of 40) overlaps the next, and E = 1e5 sits at DN
/// 3900 in the shortest while E = 1 reaches DN 132 in the longest.
const BRACKET: [(f64, f64); 4] = [(0.039, 1.0), (0.585, 1.0), (4.3875, 2.0), (131.625, 1.0)];

/// "Well exposed": a DN at least this far from black and from saturation. Why 100: a rounding
/// error of 0.5 DN is then at most 0.5%, and the hat bounds every other frame's share of error
/// (`w(z) * 0.5 / z <= 0.5` each), so the merge must land within 2% (1.5 / 100 for 3 others).
const WELL: u16 = 100;

fn linear_window(scene: &Scene) -> ExposureWindow {
    let mut win = ExposureWindow::new(scene.w, scene.h, BRACKET.len()).unwrap();
    for (k, &(t, g)) in BRACKET.iter().enumerate() {
        win.push(&scene.expose(t, g, &|x| x), meta(k as u64, t, g))
            .unwrap();
    }
    win
}

fn pool(n: usize) -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .build()
        .unwrap()
}

#[test]
fn bracket_spanning_1e5_merges_within_2_percent_and_flags_only_all_saturated() {
    // 300 columns: more than one 256-pixel chunk per row, and a ragged last chunk.
    let scene = Scene::spanning_1e5(300, 40, 7);
    let win = linear_window(&scene);
    let resp = Response::linear(MAX12).unwrap();
    let shortest = BRACKET[0].0 * BRACKET[0].1;
    for threads in [1, 2, 3] {
        let merger = HdrMerger::new(threads).unwrap();
        let mut out = Rgbp::new(scene.w, scene.h);
        let mut mask = Plane::new(scene.w, scene.h);
        let report = pool(2)
            .install(|| merger.merge(&win, &resp, &mut out, &mut mask))
            .unwrap();
        assert_eq!(report.exposures, 4);
        let mut counts = [0usize; 3];
        let mut flagged_pixels = 0;
        for i in 0..scene.w * scene.h {
            let mut any = false;
            for c in Channel::ALL {
                let ci = c.index();
                let e = scene.e[ci][i];
                let v = out.planes[ci].data()[i] as f64;
                let dns: Vec<u16> = win.iter().map(|(f, _)| f.planes[ci].data()[i]).collect();
                let flagged = mask.data()[i] & saturation_bit(c) != 0;
                let all_sat = dns.iter().all(|&z| z == MAX12);
                assert_eq!(flagged, all_sat, "pixel {i} channel {c:?}: dns {dns:?}");
                any |= all_sat;
                if all_sat {
                    // The lower bound from the shortest exposure, and it is a lower bound.
                    let bound = MAX12 as f64 / shortest;
                    assert!(
                        (v - bound).abs() <= 1e-6 * bound && v <= e,
                        "{i} {c:?} {v} {e}"
                    );
                    counts[0] += 1;
                } else if dns.iter().all(|&z| z == 0) {
                    assert_eq!(v, 0.0, "pixel {i} channel {c:?} black in every exposure");
                    assert_eq!(e, 0.0);
                    counts[1] += 1;
                } else {
                    // This scene has no gaps: every other sample is well exposed somewhere.
                    assert!(
                        dns.iter().any(|&z| (WELL..=MAX12 - WELL).contains(&z)),
                        "{dns:?}"
                    );
                    let rel = (v - e).abs() / e;
                    assert!(
                        rel <= 0.02,
                        "pixel {i} channel {c:?}: {v} vs true {e} ({dns:?})"
                    );
                    counts[2] += 1;
                }
                let samples: Vec<(u16, f64)> = dns
                    .iter()
                    .zip(BRACKET)
                    .map(|(&z, (t, g))| (z, t * g))
                    .collect();
                let (rv, rf) = merge_sample_reference(&resp, c, &samples);
                assert_eq!(rf, flagged);
                assert!(
                    (v - rv).abs() <= 1e-5 * rv.abs().max(1e-3),
                    "{i} {c:?} {v} {rv}"
                );
            }
            flagged_pixels += usize::from(any);
            assert_eq!(any, mask.data()[i] != 0);
        }
        assert_eq!(report.saturated_pixels, flagged_pixels);
        // Every kind of pixel occurred, so no branch went untested.
        assert!(counts.iter().all(|&n| n > 100), "{counts:?}");
    }
}

#[test]
fn sample_well_exposed_in_one_frame_gets_exactly_its_value() {
    // Pixel 0: DN 100 in the 1 s exposure, saturated in the 10000 s one -> exactly 100.
    // Pixel 1: black in the 1 s exposure, DN 3000 in the 10000 s one -> exactly 0.3.
    let mut win = ExposureWindow::new(2, 1, 2).unwrap();
    let mut a = Rgbp::new(2, 1);
    let mut b = Rgbp::new(2, 1);
    for c in 0..4 {
        a.planes[c].data_mut().copy_from_slice(&[100, 0]);
        b.planes[c].data_mut().copy_from_slice(&[MAX12, 3000]);
    }
    win.push(&a, meta(1, 1.0, 1.0)).unwrap();
    win.push(&b, meta(2, 2000.0, 5.0)).unwrap();
    let mut out = Rgbp::new(2, 1);
    let mut mask = Plane::new(2, 1);
    let resp = Response::linear(MAX12).unwrap();
    HdrMerger::new(1)
        .unwrap()
        .merge(&win, &resp, &mut out, &mut mask)
        .unwrap();
    for c in 0..4 {
        let got = out.planes[c].data();
        assert!(
            (got[0] - 100.0).abs() <= 100.0 * 2.0 * f32::EPSILON,
            "{}",
            got[0]
        );
        assert!(
            (got[1] - 0.3).abs() <= 0.3 * 2.0 * f32::EPSILON,
            "{}",
            got[1]
        );
    }
    assert_eq!(mask.data(), &[0, 0]);
}

#[test]
fn lut_linearisation_gives_the_radiance_of_the_linear_case() {
    // Per channel a power-law response DN = M (X / M)^(1 / gamma) (channel P stays linear, as
    // an identity LUT), and its exact inverse as the LUT: g^-1(z) = M (z / M)^gamma.
    let gammas = [1.8f64, 2.2, 2.6, 1.0];
    let m = MAX12 as f64;
    let scene = Scene::spanning_1e5(300, 20, 11);
    let lut_resp = Response::from_fn(MAX12, |c, z| {
        (m * (f64::from(z) / m).powf(gammas[c.index()])) as f32
    })
    .unwrap();
    let mut lut_win = ExposureWindow::new(scene.w, scene.h, 4).unwrap();
    for (k, &(t, g)) in BRACKET.iter().enumerate() {
        let mut f = Rgbp::new(scene.w, scene.h);
        for (c, gamma) in gammas.iter().enumerate() {
            let one = scene.expose(t, g, &|x| m * (x / m).powf(1.0 / gamma));
            f.planes[c] = one.planes[c].clone();
        }
        lut_win.push(&f, meta(k as u64, t, g)).unwrap();
    }
    let lin_win = linear_window(&scene);
    let merger = HdrMerger::new(2).unwrap();
    let (mut a, mut b) = (Rgbp::new(scene.w, scene.h), Rgbp::new(scene.w, scene.h));
    let (mut ma, mut mb) = (Plane::new(scene.w, scene.h), Plane::new(scene.w, scene.h));
    let linear = Response::linear(MAX12).unwrap();
    pool(2).install(|| {
        merger.merge(&lut_win, &lut_resp, &mut a, &mut ma).unwrap();
        merger.merge(&lin_win, &linear, &mut b, &mut mb).unwrap();
    });
    assert_eq!(ma, mb, "the same pixels saturate whatever the response");
    let mut checked = 0;
    for c in 0..4 {
        for i in 0..scene.w * scene.h {
            let (va, vb, e) = (
                a.planes[c].data()[i] as f64,
                b.planes[c].data()[i] as f64,
                scene.e[c][i],
            );
            if ma.data()[i] & (1 << c) != 0 {
                assert_eq!(va, vb, "the saturation bound is lin(max) / t either way");
            } else if e == 0.0 {
                assert_eq!((va, vb), (0.0, 0.0));
            } else {
                assert!(
                    (va - e).abs() <= 0.02 * e,
                    "LUT channel {c} pixel {i}: {va} vs {e}"
                );
                assert!(
                    (va - vb).abs() <= 0.02 * vb,
                    "channel {c} pixel {i}: {va} vs {vb}"
                );
                checked += 1;
            }
        }
    }
    assert!(checked > 4 * scene.w * scene.h * 8 / 10, "{checked}");
    // A LUT that is not the inverse (the identity on a gamma-encoded channel) must be far off:
    // the test above can fail.
    let mut wrong = lut_resp.clone();
    wrong.channels[1] = Linearisation::Linear;
    merger.merge(&lut_win, &wrong, &mut a, &mut ma).unwrap();
    let bad = (0..scene.w * scene.h)
        .filter(|&i| scene.e[1][i] > 0.0 && ma.data()[i] == 0)
        .filter(|&i| ((a.planes[1].data()[i] as f64) - scene.e[1][i]).abs() > 0.1 * scene.e[1][i])
        .count();
    assert!(bad > scene.w * scene.h / 2, "{bad}");
}

#[test]
fn hat_weight_is_zero_at_black_and_saturation_and_positive_inside() {
    for max in [2u16, 255, 1023, MAX12, 65535] {
        assert_eq!(hat_weight(0, max), 0.0);
        assert_eq!(hat_weight(max, max), 0.0);
        if max < u16::MAX {
            assert_eq!(
                hat_weight(max + 1, max),
                0.0,
                "above saturation is clipped data"
            );
            assert_eq!(hat_weight(u16::MAX, max), 0.0);
        }
        let step = (max as usize / 5000).max(1);
        for z in (1..max).step_by(step) {
            let w = hat_weight(z, max);
            assert!(w > 0.0, "w({z}) at max {max}");
            assert_eq!(w, hat_weight(max - z, max), "symmetric");
            assert!(w <= max as f32 / 2.0);
        }
        assert_eq!(
            hat_weight(max / 2, max),
            (max / 2) as f32,
            "peak at mid-scale"
        );
    }
    assert_eq!(hat_weight(1, MAX12), 1.0);
    assert_eq!(hat_weight(1000, MAX12), 1000.0);
    assert_eq!(hat_weight(4000, MAX12), 95.0);
}

fn flat_frame(w: usize, h: usize, v: u16) -> Rgbp<u16> {
    let mut f = Rgbp::new(w, h);
    for (c, p) in f.planes.iter_mut().enumerate() {
        p.data_mut().fill(v + c as u16);
    }
    f
}

#[test]
fn window_keeps_the_last_n_with_their_metadata_and_merges_while_filling() {
    let (w, h) = (5, 3);
    let mut win = ExposureWindow::new(w, h, 3).unwrap();
    assert!(win.is_empty() && win.capacity() == 3);
    let resp = Response::linear(MAX12).unwrap();
    let merger = HdrMerger::new(1).unwrap();
    let mut out = Rgbp::new(w, h);
    let mut mask = Plane::new(w, h);
    // Five frames (N + 2): DN 100 k, exposure k ms; alternate copying and swapping.
    for k in 1..=5u64 {
        let m = meta(100 + k, k as f64 * 1e-3, 1.0);
        let f = flat_frame(w, h, 100 * k as u16);
        if k % 2 == 0 {
            let mut spare = f;
            win.push_swap(&mut spare, m).unwrap();
            assert_eq!((spare.width(), spare.height()), (w, h));
        } else {
            win.push(&f, m).unwrap();
        }
        assert_eq!(win.len(), (k as usize).min(3));
        assert_eq!(win.newest().unwrap().1, &m);
        // One output per incoming exposure, also while filling: every frame sees the same
        // radiance (DN 100 k over k ms), so the merge is exactly 1e5 per DN step on channel R.
        merger.merge(&win, &resp, &mut out, &mut mask).unwrap();
        assert!(
            out.planes[0].data().iter().all(|&v| (v - 1e5).abs() < 1.0),
            "frame {k}"
        );
    }
    assert!(win.is_full());
    let kept: Vec<FrameMeta> = win.iter().map(|(_, m)| *m).collect();
    assert_eq!(
        kept,
        (3..=5)
            .map(|k| meta(100 + k, k as f64 * 1e-3, 1.0))
            .collect::<Vec<_>>()
    );
    for (i, k) in (3..=5u16).enumerate() {
        let (f, m) = win.get(i).unwrap();
        assert_eq!(m.sequence, 100 + k as u64);
        for c in 0..4 {
            assert!(
                f.planes[c].data().iter().all(|&v| v == 100 * k + c as u16),
                "{k} {c}"
            );
        }
    }
    assert!(win.get(3).is_none());
    win.clear();
    assert!(win.is_empty());
    let e = merger.merge(&win, &resp, &mut out, &mut mask).unwrap_err();
    assert!(e.to_string().contains("no exposure"), "{e}");
}

#[test]
fn bad_brackets_and_outputs_are_errors_with_clear_messages() {
    let (w, h) = (6, 4);
    let mut win = ExposureWindow::new(w, h, 2).unwrap();
    let f = flat_frame(w, h, 10);
    win.push(&f, meta(1, 0.01, 1.0)).unwrap();

    let e = win
        .push(&flat_frame(w, h + 1, 10), meta(2, 0.02, 1.0))
        .unwrap_err();
    assert!(matches!(e, PipelineError::Geometry { .. }), "{e}");
    assert!(
        e.to_string().contains("6x5") && e.to_string().contains("6x4"),
        "{e}"
    );
    let mut odd = flat_frame(w, h, 10);
    odd.planes[2] = Plane::new(w - 1, h);
    assert!(win
        .push(&odd, meta(2, 0.02, 1.0))
        .unwrap_err()
        .to_string()
        .contains("plane 2"));

    let e = win.push(&f, meta(2, 0.0, 1.0)).unwrap_err().to_string();
    assert!(e.starts_with("exposure_s") && e.contains("positive"), "{e}");
    let e = win
        .push(&f, meta(2, 0.02, f64::NAN))
        .unwrap_err()
        .to_string();
    assert!(e.starts_with("analogue_gain"), "{e}");
    // Duplicate exposure x gain (5 ms x 2 = 10 ms x 1).
    let e = win.push(&f, meta(2, 0.005, 2.0)).unwrap_err().to_string();
    assert!(
        e.contains("distinct exposures") && e.contains("frame 1"),
        "{e}"
    );
    let e = win.push(&f, meta(1, 0.02, 1.0)).unwrap_err().to_string();
    assert!(e.contains("already in the exposure window"), "{e}");
    assert_eq!(win.len(), 1, "a rejected frame changes nothing");

    // Once full, the frame about to leave may repeat: a bracket cycling its exposures.
    win.push(&f, meta(2, 0.02, 1.0)).unwrap();
    win.push(&f, meta(3, 0.01, 1.0)).unwrap();
    assert!(
        win.push(&f, meta(4, 0.01, 1.0)).is_err(),
        "frame 3 stays, same exposure"
    );

    let resp = Response::linear(MAX12).unwrap();
    let merger = HdrMerger::new(1).unwrap();
    let mut out = Rgbp::new(w, h);
    let mut mask = Plane::new(w, h);
    let e = merger
        .merge(&win, &resp, &mut Rgbp::new(w, h - 1), &mut mask)
        .unwrap_err();
    assert!(e.to_string().starts_with("out: 6x3"), "{e}");
    let e = merger
        .merge(&win, &resp, &mut out, &mut Plane::new(1, 1))
        .unwrap_err();
    assert!(e.to_string().starts_with("mask: 1x1"), "{e}");
    let t = ColorTransform::default();
    let mut y = Plane::new(w, h);
    let e = merger.merge_lmsr(&win, &resp, &t, &mut out, &mut Plane::new(2, 2), &mut mask);
    assert!(e.unwrap_err().to_string().starts_with("y: 2x2"));
    let bad_t = ColorTransform { scale: -1.0, ..t };
    let e = merger
        .merge_lmsr(&win, &resp, &bad_t, &mut out, &mut y, &mut mask)
        .unwrap_err();
    assert!(e.to_string().contains("scale"), "{e}");

    // Responses.
    let short = Response::from_luts(MAX12, std::array::from_fn(|_| vec![1.0; 10]));
    assert!(short
        .unwrap_err()
        .to_string()
        .contains("10 entries, but DN 0..=4095 needs 4096"));
    let mut falling: Vec<f32> = (0..=MAX12).map(f32::from).collect();
    falling[7] = 3.0;
    let luts = [
        falling.clone(),
        vec![0.0; 4096],
        vec![0.0; 4096],
        vec![0.0; 4096],
    ];
    let e = Response::from_luts(MAX12, luts).unwrap_err().to_string();
    assert!(e.contains("channel R") && e.contains("monotonic"), "{e}");
    let mut nan = resp.clone();
    let mut v: Vec<f32> = (0..=MAX12).map(f32::from).collect();
    v[9] = f32::NAN;
    nan.channels[3] = Linearisation::Lut(v);
    let e = merger
        .merge(&win, &nan, &mut out, &mut mask)
        .unwrap_err()
        .to_string();
    assert!(e.contains("channel P") && e.contains("entry 9"), "{e}");
    assert!(Response::linear(1).is_err());
    let flat = Response::from_luts(MAX12, std::array::from_fn(|_| vec![0.0; 4096]));
    assert!(flat.unwrap_err().to_string().contains("must rise"));

    // Construction.
    assert!(ExposureWindow::new(w, h, 0)
        .unwrap_err()
        .to_string()
        .contains("1 to 16"));
    assert!(ExposureWindow::new(w, h, MAX_EXPOSURES + 1).is_err());
    assert!(ExposureWindow::new(0, h, 2).is_err());
    assert!(HdrMerger::new(0).is_err());
}

/// The worst difference of `got` (L, M, S, R and Y) from `want`, in units of the bound the
/// AVX2 all-channel merge (`merge/all_channels.rs`, FMA) must keep: `1e-6 sum_i |k_i m_i|` with
/// `m` the merged R, G, B, P (`rgbp`) and `k` the matrix row. Why that bound: each of the <= 4
/// sums of the merge and the 4 steps of the matrix rounds once less or differently with FMA,
/// at most 2^-24 of the terms' magnitude each; 13 of them (4 exposures) are 7.7e-7. 0 where the
/// bits are equal.
fn lmsr_error(
    t: &ColorTransform,
    rgbp: &Rgbp<f32>,
    got: &Rgbp<f32>,
    got_y: &Plane<f32>,
    want: &Rgbp<f32>,
    want_y: &Plane<f32>,
) -> f64 {
    let k = t.coeffs().0;
    let mut worst = 0.0f64;
    for i in 0..rgbp.planes[0].data().len() {
        let m: [f64; 4] = std::array::from_fn(|c| rgbp.planes[c].data()[i] as f64);
        for (e, ke) in k.iter().enumerate() {
            let (g, w) = if e < 4 {
                (got.planes[e].data()[i], want.planes[e].data()[i])
            } else {
                (got_y.data()[i], want_y.data()[i])
            };
            if g == w {
                continue;
            }
            let scale: f64 = ke.iter().zip(&m).map(|(&k, m)| (k as f64 * m).abs()).sum();
            worst = worst.max((g as f64 - w as f64).abs() / (1e-6 * scale));
        }
    }
    worst
}

#[test]
fn fused_merge_lmsr_equals_merge_then_matrix_and_parallel_equals_serial() {
    let scene = Scene::spanning_1e5(300, 13, 3);
    let win = linear_window(&scene);
    let resp = Response::linear(MAX12).unwrap();
    let t = ColorTransform::new(Mat4::PAPER_A, 0.01).unwrap();
    let (w, h) = (scene.w, scene.h);
    let mut rgbp = Rgbp::new(w, h);
    let mut mask = Plane::new(w, h);
    let serial = HdrMerger::new(1).unwrap();
    serial.merge(&win, &resp, &mut rgbp, &mut mask).unwrap();
    let mut lmsr = Rgbp::new(w, h);
    let mut y = Plane::new(w, h);
    t.apply(&rgbp, &mut lmsr, &mut y).unwrap();
    let mut serial_lmsr: Option<(Rgbp<f32>, Plane<f32>)> = None;
    for threads in [1, 2, 4] {
        let merger = HdrMerger::new(threads).unwrap();
        let mut rgbp2 = Rgbp::new(w, h);
        let mut mask2 = Plane::new(w, h);
        let mut lmsr2 = Rgbp::new(w, h);
        let mut y2 = Plane::new(w, h);
        let mut mask3 = Plane::new(w, h);
        pool(2).install(|| {
            merger.merge(&win, &resp, &mut rgbp2, &mut mask2).unwrap();
            merger
                .merge_lmsr(&win, &resp, &t, &mut lmsr2, &mut y2, &mut mask3)
                .unwrap();
        });
        assert_eq!(rgbp2, rgbp, "bands change nothing, bit for bit");
        assert_eq!(mask2, mask);
        assert_eq!(mask3, mask);
        // The fused pass runs the matrix in the order of `ColorTransform::apply`: the same bits
        // without FMA, within FMA's rounding on AVX2 (`merge/all_channels.rs`).
        let worst = lmsr_error(&t, &rgbp, &lmsr2, &y2, &lmsr, &y);
        assert!(worst <= 1.0, "threads {threads}: {worst} of the bound");
        match &serial_lmsr {
            None => serial_lmsr = Some((lmsr2.clone(), y2.clone())),
            Some((l, yy)) => {
                assert_eq!(&lmsr2, l, "threads {threads}: bands change nothing");
                assert_eq!(&y2, yy, "threads {threads}: bands change nothing");
            }
        }
        // Without the Y plane: the same L, M, S, R and mask, bit for bit.
        let mut lmsr3 = Rgbp::new(w, h);
        let mut mask4 = Plane::new(w, h);
        pool(2).install(|| {
            merger
                .merge_lmsr_without_y(&win, &resp, &t, &mut lmsr3, &mut mask4)
                .unwrap();
        });
        assert_eq!(lmsr3, lmsr2, "without y, threads {threads}");
        assert_eq!(mask4, mask);
    }
}

#[test]
fn every_isa_and_window_length_gives_the_reference_bit_for_bit() {
    // Lengths 1-4 take the fused kernel, 5-6 the accumulating one; both must agree with the
    // f64 reference, and every instruction set with the scalar build exactly.
    let scene = Scene::spanning_1e5(270, 6, 5);
    let m = MAX12 as f64;
    let lut = Response::from_luts(
        MAX12,
        std::array::from_fn(|c| {
            (0..=MAX12)
                .map(|z| (m * (z as f64 / m).powf(1.0 + 0.3 * c as f64)) as f32)
                .collect()
        }),
    )
    .unwrap();
    let linear = Response::linear(MAX12).unwrap();
    let exposures: Vec<f64> = (0..6).map(|k| 0.039 * 6f64.powi(k)).collect();
    for len in 1..=6 {
        let mut win = ExposureWindow::new(scene.w, scene.h, len).unwrap();
        // Two frames of other exposures first, so the window has wrapped around its slots.
        let ts = [0.07, 0.09].iter().chain(&exposures[..len]);
        for (n, &t) in ts.enumerate() {
            win.push(&scene.expose(t, 1.0, &|x| x), meta(n as u64, t, 1.0))
                .unwrap();
        }
        assert_eq!(
            win.iter().map(|(_, m)| m.exposure_s).collect::<Vec<_>>(),
            exposures[..len]
        );
        for resp in [&linear, &lut] {
            let mut want = Rgbp::new(scene.w, scene.h);
            let mut want_mask = Plane::new(scene.w, scene.h);
            let scalar = HdrMerger::new(1).unwrap().with_isa(Isa::Scalar).unwrap();
            scalar.merge(&win, resp, &mut want, &mut want_mask).unwrap();
            for i in 0..scene.w * scene.h {
                for c in Channel::ALL {
                    let samples: Vec<(u16, f64)> = win
                        .iter()
                        .map(|(f, m)| (f.planes[c.index()].data()[i], m.exposure_s))
                        .collect();
                    let (rv, rf) = merge_sample_reference(resp, c, &samples);
                    let v = want.planes[c.index()].data()[i] as f64;
                    assert!(
                        (v - rv).abs() <= 1e-5 * rv.abs().max(1e-3),
                        "len {len} {i} {c:?}"
                    );
                    assert_eq!(want_mask.data()[i] & saturation_bit(c) != 0, rf);
                }
            }
            for isa in Isa::all_supported() {
                let merger = HdrMerger::new(1).unwrap().with_isa(isa).unwrap();
                assert_eq!(merger.isa(), isa);
                let mut got = Rgbp::new(scene.w, scene.h);
                let mut mask = Plane::new(scene.w, scene.h);
                merger.merge(&win, resp, &mut got, &mut mask).unwrap();
                assert_eq!(got, want, "{isa} len {len}");
                assert_eq!(mask, want_mask, "{isa} len {len}");
            }
        }
    }
}

#[test]
fn merge_lmsr_matches_the_scalar_reference_on_every_isa_and_window_length() {
    // The AVX2 build merges linear windows of 1-4 exposures with the matrix in one loop, with
    // FMA (`merge/all_channels.rs`): its L, M, S, R, Y must be within FMA's rounding of the
    // scalar build's and its mask the same, also where pixels are saturated in every exposure
    // (the fix-up after the loop) and in the last pixels of a row (270 = 33 blocks of 8 + 6).
    // Every other case (SSE4.1, NEON, LUT windows, 5-6 exposures) runs the channel-by-channel
    // path: the scalar build's bits. The AVX-512 copy (`merge/all_channels_avx512.rs`) must
    // give the AVX2 kernel's bits but in a row's last `w % 8` pixels (the AVX2 kernel's scalar
    // tail), the same operations on 16 lanes, its last block masked (270 = 16 blocks of 16 +
    // 14; 1540 = two 768-pixel pieces + 4, a row's last piece 4; 12: one masked block).
    for width in [270, 1540, 12] {
        lmsr_on_every_isa(width);
    }
}

/// The pipeline pushes its demosaic's planes with a bound (`push_swap_bounded`: at most
/// `white - black`, the response's `max_dn`), and the all-channel kernels then skip their
/// per-sample clamp: the same bits as a window pushed without one, on every ISA.
#[test]
fn a_window_bounded_by_max_dn_merges_to_the_same_bits_without_the_clamp() {
    let scene = Scene::spanning_1e5(270, 5, 11);
    let t = ColorTransform::new(Mat4::PAPER_A, 0.01).unwrap();
    let linear = Response::linear(MAX12).unwrap();
    let (w, h) = (scene.w, scene.h);
    for len in 1..=4 {
        let mut plain = ExposureWindow::new(w, h, len).unwrap();
        let mut bounded = ExposureWindow::new(w, h, len).unwrap();
        for n in 0..len {
            let te = 0.039 * 6f64.powi(n as i32);
            let mut f = scene.expose(te, 1.0, &|x| x);
            plain.push(&f, meta(n as u64, te, 1.0)).unwrap();
            bounded
                .push_swap_bounded(&mut f, meta(n as u64, te, 1.0), MAX12)
                .unwrap();
        }
        assert!(bounded.samples_at_most(MAX12) && !bounded.samples_at_most(MAX12 - 1));
        assert!(!plain.samples_at_most(MAX12));
        for isa in Isa::all_supported() {
            let merger = HdrMerger::new(1).unwrap().with_isa(isa).unwrap();
            let run = |win: &ExposureWindow| {
                let (mut lmsr, mut y, mut mask) =
                    (Rgbp::new(w, h), Plane::new(w, h), Plane::new(w, h));
                merger
                    .merge_lmsr(win, &linear, &t, &mut lmsr, &mut y, &mut mask)
                    .unwrap();
                (lmsr, y, mask)
            };
            assert!(run(&bounded) == run(&plain), "{isa} len {len}");
        }
    }
}

fn lmsr_on_every_isa(width: usize) {
    let scene = Scene::spanning_1e5(width, 5, 11);
    let t = ColorTransform::new(Mat4::PAPER_A, 0.01).unwrap();
    let lut = Response::from_luts(
        MAX12,
        std::array::from_fn(|c| {
            (0..=MAX12)
                .map(|z| z as f32 * (1.0 + 0.1 * c as f32))
                .collect()
        }),
    )
    .unwrap();
    let linear = Response::linear(MAX12).unwrap();
    let (w, h) = (scene.w, scene.h);
    for len in 1..=6 {
        let mut win = ExposureWindow::new(w, h, len).unwrap();
        for n in 0..len {
            let te = 0.039 * 6f64.powi(n as i32);
            win.push(&scene.expose(te, 1.0, &|x| x), meta(n as u64, te, 1.0))
                .unwrap();
        }
        for resp in [&linear, &lut] {
            let run = |isa: Isa| {
                let merger = HdrMerger::new(1).unwrap().with_isa(isa).unwrap();
                let (mut lmsr, mut y, mut mask) =
                    (Rgbp::new(w, h), Plane::new(w, h), Plane::new(w, h));
                let rep = merger
                    .merge_lmsr(&win, resp, &t, &mut lmsr, &mut y, &mut mask)
                    .unwrap();
                let (mut lmsr2, mut mask2) = (Rgbp::new(w, h), Plane::new(w, h));
                merger
                    .merge_lmsr_without_y(&win, resp, &t, &mut lmsr2, &mut mask2)
                    .unwrap();
                assert_eq!(lmsr2, lmsr, "{isa} len {len}: without Y");
                assert_eq!(mask2, mask, "{isa} len {len}: without Y");
                (lmsr, y, mask, rep.saturated_pixels)
            };
            let want = run(Isa::Scalar);
            // Saturated in every exposure: the 5% of pixels brighter than any frame holds
            // (their channels), in every window.
            assert!(want.3 > w * h / 50, "len {len}: {} saturated", want.3);
            let mut rgbp = Rgbp::new(w, h);
            let scalar = HdrMerger::new(1).unwrap().with_isa(Isa::Scalar).unwrap();
            scalar
                .merge(&win, resp, &mut rgbp, &mut Plane::new(w, h))
                .unwrap();
            let avx2 = Isa::Avx2.is_supported().then(|| run(Isa::Avx2));
            for isa in Isa::all_supported() {
                let got = run(isa);
                if let (Isa::Avx512, Some(avx2)) = (isa, &avx2) {
                    // The AVX2 kernel merges a row's last `w % 8` pixels with the scalar
                    // kernel (no FMA); the AVX-512 one with FMA, as every other pixel: those
                    // are within FMA's bound (checked below), the rest the AVX2 bits.
                    let simd = w - w % 8;
                    for yy in 0..h {
                        let row = yy * w..yy * w + simd;
                        for c in 0..4 {
                            let (a, b) = (&got.0.planes[c].data(), &avx2.0.planes[c].data());
                            assert_eq!(a[row.clone()], b[row.clone()], "avx512 len {len} w {w}");
                        }
                        let (a, b) = (got.1.data(), avx2.1.data());
                        assert_eq!(a[row.clone()], b[row], "avx512 len {len} w {w}: Y");
                    }
                }
                let fma =
                    isa.without_avx512() == Isa::Avx2 && std::ptr::eq(resp, &linear) && len <= 4;
                if fma {
                    let worst = lmsr_error(&t, &rgbp, &got.0, &got.1, &want.0, &want.1);
                    eprintln!("{isa} len {len}: worst difference {worst:.3} of the bound");
                    assert!(worst <= 1.0, "{isa} len {len}: {worst} of the bound");
                    assert!(worst > 0.0, "{isa} len {len}: FMA should round differently");
                } else {
                    assert_eq!(got.0, want.0, "{isa} len {len}: L, M, S, R");
                    assert_eq!(got.1, want.1, "{isa} len {len}: Y");
                }
                assert_eq!(got.2, want.2, "{isa} len {len}: mask");
                assert_eq!(got.3, want.3, "{isa} len {len}: saturated count");
            }
        }
    }
}

/// Longer exposures count more: a short exposure's noisy near-black sample must not pull the
/// merge away from the long exposure's clean one. True radiance 1000 DN/s; the 10 ms frame
/// reads 14 DN (10 + 4 noise, an estimate of 1400), the 1 s frame 1000 DN. Weighting by the
/// hat alone gives (14 * 1400 + 1000 * 1000) / 1014 = 1005.5 (0.55% off); weighting by hat x
/// exposure gives (14 * 14 + 1000 * 1000) / (0.14 + 1000) = 1000.06.
#[test]
fn longer_exposures_outweigh_noisy_short_ones() {
    let response = Response::linear(4095).unwrap();
    let (v, flagged) = merge_sample_reference(&response, Channel::G, &[(14, 0.01), (1000, 1.0)]);
    assert!(!flagged);
    assert!((v - 1000.0).abs() / 1000.0 < 5e-4, "merged {v}");
    // The kernels agree with the reference.
    let (w, h) = (16, 2);
    let mut window = ExposureWindow::new(w, h, 2).unwrap();
    for (seq, (dn, t)) in [(14u16, 0.01), (1000, 1.0)].into_iter().enumerate() {
        let mut planes: Rgbp<u16> = Rgbp::new(w, h);
        for p in planes.planes.iter_mut() {
            p.data_mut().fill(dn);
        }
        let meta = FrameMeta {
            sequence: seq as u64,
            timestamp_ns: seq as u64,
            exposure_s: t,
            analogue_gain: 1.0,
        };
        window.push(&planes, meta).unwrap();
    }
    for isa in Isa::all_supported() {
        let mut out: Rgbp<f32> = Rgbp::new(w, h);
        let mut mask = Plane::new(w, h);
        HdrMerger::new(1)
            .unwrap()
            .with_isa(isa)
            .unwrap()
            .merge(&window, &response, &mut out, &mut mask)
            .unwrap();
        let got = out.planes[1].data()[0] as f64;
        assert!((got - v).abs() / v < 1e-5, "{isa}: {got} vs reference {v}");
    }
}

/// CPU time of this thread so far, ns (`/proc/thread-self/schedstat`; wall time elsewhere).
fn thread_cpu_ns(wall: std::time::Instant) -> f64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse::<f64>().ok())
        .unwrap_or_else(|| wall.elapsed().as_nanos() as f64)
}

/// The benchmark's bracket (`benches/radiance.rs`): 3 exposures of 1320x736, DN spread over
/// the range, the longest clipping about 30%.
fn speed_bracket(h: usize) -> ExposureWindow {
    let w = 1320;
    let mut win = ExposureWindow::new(w, h, 3).unwrap();
    let mut s = 1u32;
    for (k, t) in [0.001, 0.008, 0.064].into_iter().enumerate() {
        let mut f = Rgbp::new(w, h);
        for p in &mut f.planes {
            for v in p.data_mut() {
                s = s.wrapping_mul(1664525).wrapping_add(1013904223);
                *v = ((s >> 16) as f32 * (k as f32 + 1.0) * 0.03).min(MAX12 as f32) as u16;
            }
        }
        win.push(&f, meta(k as u64, t, 1.0)).unwrap();
    }
    win
}

/// Runs `frame` `n` times (after one warm-up): least and median wall time and, with one
/// thread, this thread's mean CPU time per frame, ms (CPU time is read over all `n` frames:
/// the kernel's counter advances in scheduler ticks, too coarse for one short frame).
fn time_frames(
    threads: usize,
    pool: &rayon::ThreadPool,
    n: usize,
    frame: &mut (dyn FnMut() + Send),
) -> String {
    let wall = std::time::Instant::now();
    // One thread runs on this thread (no rayon), so its CPU time is this thread's.
    let mut run = || {
        if threads == 1 {
            frame()
        } else {
            pool.install(&mut *frame)
        }
    };
    run();
    let c0 = thread_cpu_ns(wall);
    let mut times: Vec<f64> = (0..n)
        .map(|_| {
            let t0 = std::time::Instant::now();
            run();
            t0.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    let cpu = (thread_cpu_ns(wall) - c0) / n as f64 * 1e-6;
    times.sort_by(f64::total_cmp);
    let cpu = if threads == 1 {
        format!(", mean thread CPU {cpu:.3} ms")
    } else {
        String::new()
    };
    format!(
        "min {:.3} ms, median {:.3} ms (wall){cpu}",
        times[0],
        times[n / 2]
    )
}

#[test]
#[ignore = "timing; run with --release --ignored --nocapture (criterion: cargo bench --bench radiance)"]
fn speed_on_a_1320x736_bracket() {
    // The whole frame (60 frames), then a 64-row band that stays in L2 (400 frames): the
    // first is what the pipeline sees, the second the kernel's arithmetic alone.
    for (h, n) in [(736, 60), (64, 400)] {
        speed_on(h, n);
    }
}

fn speed_on(h: usize, n: usize) {
    println!("1320x{h}:");
    let win = speed_bracket(h);
    let (w, h) = (win.width(), win.height());
    let linear = Response::linear(MAX12).unwrap();
    let lut = Response::from_fn(MAX12, |_, z| f32::from(z).powf(1.05)).unwrap();
    let mut rgbp = Rgbp::new(w, h);
    let mut lmsr = Rgbp::new(w, h);
    let mut y = Plane::new(w, h);
    let mut mask = Plane::new(w, h);
    for threads in [1usize, 2] {
        let pool = pool(threads);
        let t = ColorTransform {
            threads,
            ..ColorTransform::new(Mat4::PAPER_A, 1.0).unwrap()
        };
        for isa in [Isa::detect(), Isa::Scalar] {
            let m = HdrMerger::new(threads).unwrap().with_isa(isa).unwrap();
            for (name, resp) in [("linear", &linear), ("lut", &lut)] {
                let r = time_frames(threads, &pool, n, &mut || {
                    m.merge_lmsr(&win, resp, &t, &mut lmsr, &mut y, &mut mask)
                        .unwrap();
                });
                println!("merge+matrix fused {name} {isa} threads {threads}: {r}");
            }
        }
        let m = HdrMerger::new(threads).unwrap();
        let r = time_frames(threads, &pool, n, &mut || {
            m.merge(&win, &linear, &mut rgbp, &mut mask).unwrap();
            t.apply(&rgbp, &mut lmsr, &mut y).unwrap();
        });
        println!("merge then matrix linear threads {threads}: {r}");
    }
}
