//! Physical properties of the virtual camera, each checked against an independent computation
//! from the simulated sensor's own formulas (calibration/src/sensor.rs): mean DN and noise of a
//! ColorChecker patch, linearity, saturation, salt-and-pepper rate, determinism, illuminant
//! colour, the dark-room step, walkers and camera motion.

use mesopic_calibration::spectra::product;
use mesopic_calibration::{SimulatedSensor, Spectra};
use mesopic_platform::virtual_camera::scenario::{Illuminant, Scenario};
use mesopic_platform::virtual_camera::scene::{unit_white, Layout};
use mesopic_platform::virtual_camera::{
    CameraMotion, ExposureMode, VirtualCamera, VirtualCameraConfig,
};
use mesopic_platform::{BracketEntry, BracketSchedule, FrameSource, RawFrameBuf};

const W: usize = 264;
const H: usize = 148;

fn fixed(entries: &[(f64, f64)]) -> ExposureMode {
    let e: Vec<BracketEntry> = entries
        .iter()
        .map(|&(exposure_s, gain)| BracketEntry { exposure_s, gain })
        .collect();
    ExposureMode::Fixed(BracketSchedule::new(&e).unwrap())
}

fn chart(l: f64, illuminant: Illuminant, exposure: ExposureMode) -> VirtualCameraConfig {
    let mut c = VirtualCameraConfig::new(Scenario::Chart {
        luminance_cd_m2: l,
        illuminant,
    });
    c.width = W;
    c.height = H;
    c.exposure = exposure;
    c
}

/// Pixel rectangle of the central half of ColorChecker patch `p` (0-based chart order).
fn patch_rect(cfg: &VirtualCameraConfig, p: usize) -> (usize, usize, usize, usize) {
    let cam = VirtualCamera::new(cfg.clone()).unwrap();
    let layout = Layout::new(W as f64 / H as f64, cam.spec());
    let (x0, y0, cell) = layout.colorchecker();
    let (i, j) = (p % 6, p / 6);
    let cx = (x0 + (i as f64 + 0.575) * cell) * H as f64;
    let cy = (y0 + (j as f64 + 0.575) * cell) * H as f64;
    let r = 0.2 * cell * H as f64;
    (
        (cx - r) as usize,
        (cy - r) as usize,
        (cx + r) as usize,
        (cy + r) as usize,
    )
}

/// Samples of channel `c` (0..4 = R, G, B, P) inside a rectangle over `frames` frames.
fn samples(
    cfg: &VirtualCameraConfig,
    rect: (usize, usize, usize, usize),
    c: usize,
    frames: usize,
) -> Vec<f64> {
    let mut cam = VirtualCamera::new(cfg.clone()).unwrap();
    let mut buf = RawFrameBuf::new(cam.format());
    let tile = cam.format().cfa;
    let mut out = Vec::new();
    for _ in 0..frames {
        cam.next_frame(&mut buf).unwrap();
        for y in rect.1..rect.3 {
            for x in rect.0..rect.2 {
                if tile.channel_at(x, y).index() == c {
                    out.push(f64::from(buf.data()[y * W + x]));
                }
            }
        }
    }
    out
}

fn mean_var(v: &[f64]) -> (f64, f64) {
    let m = v.iter().sum::<f64>() / v.len() as f64;
    (
        m,
        v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (v.len() - 1) as f64,
    )
}

#[test]
fn patch_mean_and_noise_match_the_sensor_model() {
    let sensor = SimulatedSensor::default();
    let spectra = Spectra::builtin();
    // neutral_5 (patch 22, index 21) and red (index 14), three exposure/gain/luminance cases.
    for (patch, l, t, gain) in [
        (21usize, 50.0, 0.005, 1.0),
        (21, 5.0, 0.02, 4.0),
        (14, 200.0, 0.001, 1.0),
    ] {
        let cfg = chart(l, Illuminant::D65, fixed(&[(t, gain)]));
        let rect = patch_rect(&cfg, patch);
        let (white, _) = unit_white(&spectra.d65);
        let radiance = product(&spectra.colorchecker[patch].1, &white.map(|v| v * l));
        let rates = sensor.electron_rates(&radiance);
        for (c, &rate) in rates.iter().enumerate() {
            let e = sensor.electrons(rate, t);
            let want_mean = sensor.dn(e, gain);
            // Shot + read noise, plus the 1/12 DN^2 of rounding.
            let want_var = sensor.dn_sigma(e, gain).powi(2) + 1.0 / 12.0;
            let v = samples(&cfg, rect, c, 12);
            let (m, var) = mean_var(&v);
            let se = (want_var / v.len() as f64).sqrt();
            assert!(
                (m - want_mean).abs() < 5.0 * se + 0.05,
                "patch {patch} channel {c}: mean {m:.2} vs {want_mean:.2} (n {})",
                v.len()
            );
            // The variance of n samples has a relative standard error of sqrt(2 / n).
            let rel = (2.0 / v.len() as f64).sqrt();
            assert!(
                (var / want_var - 1.0).abs() < 5.0 * rel,
                "patch {patch} channel {c}: variance {var:.2} vs {want_var:.2}"
            );
        }
    }
}

#[test]
fn signal_is_linear_in_exposure_and_clips_exactly_at_white() {
    let cfg1 = chart(50.0, Illuminant::D65, fixed(&[(0.002, 1.0)]));
    let cfg2 = chart(50.0, Illuminant::D65, fixed(&[(0.004, 1.0)]));
    let rect = patch_rect(&cfg1, 18);
    for c in 0..4 {
        let (m1, _) = mean_var(&samples(&cfg1, rect, c, 4));
        let (m2, _) = mean_var(&samples(&cfg2, rect, c, 4));
        // Twice the exposure, twice the signal above black (dark current is ~1e-5 of it).
        let ratio = (m2 - 64.0) / (m1 - 64.0);
        assert!((ratio - 2.0).abs() < 0.02, "channel {c}: ratio {ratio}");
    }
    // 1 s at 50 cd/m^2 saturates the white patch everywhere: exactly the white level.
    let cfg = chart(50.0, Illuminant::D65, fixed(&[(0.09, 1.0)]));
    let v = samples(&cfg, rect, 3, 1);
    assert!(v.iter().all(|&x| x == 4095.0), "{:?}", &v[..4]);
    let mut cam = VirtualCamera::new(cfg).unwrap();
    let mut buf = RawFrameBuf::new(cam.format());
    cam.next_frame(&mut buf).unwrap();
    assert!(buf.data().iter().all(|&x| x <= 4095));
    assert!(
        buf.data().iter().any(|&x| x < 4095),
        "dark patches stay below white"
    );
}

#[test]
fn salt_and_pepper_hits_the_requested_fraction() {
    // A dark frame: nothing near 0 or white but the salt and pepper.
    let mut cfg = chart(0.01, Illuminant::D65, fixed(&[(1e-4, 1.0)]));
    cfg.salt_and_pepper = 0.01;
    let mut cam = VirtualCamera::new(cfg).unwrap();
    let mut buf = RawFrameBuf::new(cam.format());
    let (mut salt, mut pepper) = (0usize, 0usize);
    for _ in 0..4 {
        cam.next_frame(&mut buf).unwrap();
        salt += buf.data().iter().filter(|&&v| v == 4095).count();
        pepper += buf.data().iter().filter(|&&v| v == 0).count();
    }
    let n = (4 * W * H) as f64;
    // 0.5% each: 781 expected of 156k, standard deviation 28.
    for (what, k) in [("salt", salt), ("pepper", pepper)] {
        let f = k as f64 / n;
        assert!((f - 0.005).abs() < 0.0006, "{what}: {f}");
    }
}

#[test]
fn clips_are_deterministic_for_a_seed_and_thread_count_free() {
    let mut cfg = VirtualCameraConfig::new(Scenario::Moonlight);
    cfg.width = W;
    cfg.height = H;
    let run = |cfg: &VirtualCameraConfig, threads: usize| -> Vec<Vec<u16>> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let mut cam = VirtualCamera::new(cfg.clone()).unwrap();
            let mut buf = RawFrameBuf::new(cam.format());
            (0..3)
                .map(|_| {
                    cam.next_frame(&mut buf).unwrap();
                    buf.data().to_vec()
                })
                .collect()
        })
    };
    let a = run(&cfg, 1);
    assert_eq!(a, run(&cfg, 2));
    let mut other = cfg.clone();
    other.seed = 2;
    let b = run(&other, 2);
    assert_ne!(a[0], b[0]);
    // Different seeds differ only by noise: the frame means agree to 1%.
    let mean = |v: &[u16]| v.iter().map(|&x| f64::from(x)).sum::<f64>() / v.len() as f64;
    assert!((mean(&a[0]) / mean(&b[0]) - 1.0).abs() < 0.01);
}

#[test]
fn a_tungsten_light_makes_white_redder_than_daylight() {
    let spectra = Spectra::builtin();
    let sensor = SimulatedSensor::default();
    let ratio = |ill: Illuminant| {
        let cfg = chart(30.0, ill, fixed(&[(0.004, 1.0)]));
        let rect = patch_rect(&cfg, 18);
        // 16 R and 16 B sites per frame in the patch centre: 40 frames bring the standard
        // error of the ratio under 1%.
        let r = mean_var(&samples(&cfg, rect, 0, 40)).0 - 64.0;
        let b = mean_var(&samples(&cfg, rect, 2, 40)).0 - 64.0;
        r / b
    };
    let (d65, a) = (ratio(Illuminant::D65), ratio(Illuminant::A));
    // Tungsten has about 3x less blue relative to red than daylight.
    assert!(a > 2.0 * d65, "R/B under A {a:.2}, under D65 {d65:.2}");
    // And the camera agrees with the sensor model computed directly.
    let (wa, _) = unit_white(&spectra.illuminant_a);
    let rates = sensor.electron_rates(&product(&spectra.colorchecker[18].1, &wa));
    assert!(
        (a / (rates[0] / rates[2]) - 1.0).abs() < 0.03,
        "{a} vs {}",
        rates[0] / rates[2]
    );
}

#[test]
fn dark_room_steps_from_sunlight_to_candlelight_and_auto_exposure_follows() {
    let mut cfg = VirtualCameraConfig::new(Scenario::DarkRoom);
    cfg.width = W;
    cfg.height = H;
    cfg.fps = 10.0;
    cfg.time_scale = 1.0;
    let mut cam = VirtualCamera::new(cfg.clone()).unwrap();
    let sun = cam.auto_bracket(30.0);
    let room = cam.auto_bracket(120.0);
    let short_sun = sun.entries()[0].exposure_s;
    let long_room = room.entries()[room.len() - 1].exposure_s;
    assert!(short_sun < 1e-4, "{short_sun}");
    assert!(long_room > 100.0 * short_sun, "{long_room} vs {short_sun}");
    // In sunlight the shortest exposure keeps every pixel below saturation.
    let mut buf = RawFrameBuf::new(cam.format());
    let info = cam.next_frame(&mut buf).unwrap();
    assert_eq!(info.bracket_index, 0);
    let sat = buf.data().iter().filter(|&&v| v == 4095).count();
    assert_eq!(sat, 0, "saturated pixels in the shortest sunlit exposure");
    assert!((cam.truth().white_cd_m2 - (1e4 + 1.2)).abs() < 1e-6);
    // After the step only the candle lights the room.
    cfg.start_s = 61.0;
    let mut cam = VirtualCamera::new(cfg).unwrap();
    cam.next_frame(&mut buf).unwrap();
    assert!((cam.truth().white_cd_m2 - 1.2).abs() < 1e-9);
    // The candle's scotopic share is small: a 1900 K source is red.
    assert!(cam.truth().white_scotopic_cd_m2 < 1.2);
}

/// Mean of 4x4 tiles (one value per tile) over a block.
fn block_mean(d: &[u16], x0: usize, y0: usize, n: usize) -> f64 {
    let mut s = 0.0;
    for y in y0..y0 + n {
        for x in x0..x0 + n {
            s += f64::from(d[y * W + x]);
        }
    }
    s / (n * n) as f64
}

#[test]
fn walkers_move_through_a_static_scene() {
    let mut cfg = VirtualCameraConfig::new(Scenario::Moonlight);
    cfg.width = W;
    cfg.height = H;
    cfg.exposure = fixed(&[(0.09, 16.0)]);
    let mut cam = VirtualCamera::new(cfg).unwrap();
    let mut buf = RawFrameBuf::new(cam.format());
    let mut frames = Vec::new();
    for _ in 0..21 {
        cam.next_frame(&mut buf).unwrap();
        frames.push(buf.data().to_vec());
    }
    let (a, b) = (&frames[0], &frames[20]);
    // Top band (above every head): the same scene, only noise.
    let mut top = 0.0f64;
    let mut low = 0.0f64;
    let n = 8;
    for bx in 0..W / n {
        for (by, acc) in [(1, &mut top), (H / n - 3, &mut low)] {
            let d = (block_mean(a, bx * n, by * n, n) - block_mean(b, bx * n, by * n, n)).abs();
            *acc = acc.max(d);
        }
    }
    assert!(
        low > 5.0 * top.max(1.0),
        "walkers: {low:.1} DN change vs static {top:.1}"
    );
}

#[test]
fn a_pan_shifts_the_image_by_the_known_offset() {
    let base = chart(50.0, Illuminant::D65, fixed(&[(0.004, 1.0)]));
    let mut moving = base.clone();
    // 48 px at t = 5 s (a quarter of the 20 s period): 12 whole CFA tiles.
    moving.motion = CameraMotion::Pan {
        amplitude_px: 48.0,
        period_s: 20.0,
    };
    moving.start_s = 5.0;
    let frame = |cfg: VirtualCameraConfig| {
        let mut cam = VirtualCamera::new(cfg).unwrap();
        let mut buf = RawFrameBuf::new(cam.format());
        cam.next_frame(&mut buf).unwrap();
        buf.data().to_vec()
    };
    let (s, m) = (frame(base), frame(moving));
    let n = 16;
    let (mut same, mut unshifted) = (0.0f64, 0.0f64);
    for by in 0..H / n {
        for bx in 0..(W - 48) / n {
            let a = block_mean(&m, bx * n, by * n, n);
            same = same.max((a - block_mean(&s, bx * n + 48, by * n, n)).abs());
            unshifted = unshifted.max((a - block_mean(&s, bx * n, by * n, n)).abs());
        }
    }
    assert!(same < 8.0, "shifted blocks differ by {same}");
    assert!(unshifted > 10.0 * same.max(1.0), "{unshifted}");
}
