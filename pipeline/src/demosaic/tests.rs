//! Tests of the demosaic stage against the per-pixel reference and known answers.

use super::*;
use crate::frame::MosaicView;

/// A small deterministic generator (xorshift64*), so the tests need no crate and every CPU
/// sees the same "random" mosaic.
pub(crate) struct Rng(u64);
impl Rng {
    pub(crate) fn new(seed: u64) -> Self {
        Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }
    pub(crate) fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    pub(crate) fn below(&mut self, n: u32) -> u16 {
        ((self.next() >> 32) % n as u64) as u16
    }
}

const TILES: [&str; 5] = ["SCF1WGWR", "SCF1WBWG", "SCF1WGWB", "SCF1WRWG", "RGBP"];
const DENOISERS: [Denoise; 3] = [Denoise::Impulse, Denoise::Median7, Denoise::None];
const METHODS: [Method; 2] = [Method::Paper, Method::Bilinear];

fn run(
    w: usize,
    h: usize,
    data: &[u16],
    tile: CfaTile,
    cfg: DemosaicConfig,
    black: u16,
    white: u16,
) -> Rgbp<u16> {
    let m = MosaicView::new(data, w, h, w, 12, black, white).unwrap();
    let mut d = Demosaicer::new(w, h, tile, cfg).unwrap();
    let mut out = Rgbp::new(w, h);
    d.process(&m, &mut out).unwrap();
    out
}

#[test]
fn flat_fields_come_back_exactly_flat_for_every_phase_method_and_denoiser() {
    let (w, h) = (40, 24);
    for name in TILES {
        let tile = CfaTile::parse(name).unwrap();
        // A coloured flat field: each channel its own level.
        let levels = [900u16, 2100, 450, 3000];
        let data: Vec<u16> = (0..w * h)
            .map(|i| levels[tile.channel_at(i % w, i / w).index()] + 64)
            .collect();
        for method in METHODS {
            for denoise in DENOISERS {
                for isa in Isa::all_supported() {
                    for threads in [1, 2] {
                        let cfg = DemosaicConfig {
                            method,
                            denoise,
                            isa,
                            threads,
                            ..Default::default()
                        };
                        let out = run(w, h, &data, tile, cfg, 64, 4095);
                        for c in Channel::ALL {
                            let want = levels[c.index()];
                            assert!(
                                out.plane(c).data().iter().all(|&v| v == want),
                                "{name} {method:?} {denoise:?} {isa} threads {threads}: channel {c:?} not flat {want}"
                            );
                        }
                    }
                }
            }
        }
    }
}

#[test]
fn every_isa_equals_the_per_pixel_reference_on_random_mosaics() {
    for (w, h) in [(48, 32), (20, 12), (132, 68), (8, 8)] {
        for name in ["SCF1WGWR", "SCF1WRWG", "RGBP"] {
            let tile = CfaTile::parse(name).unwrap();
            let mut rng = Rng::new((w * h) as u64);
            let data: Vec<u16> = (0..w * h).map(|_| rng.below(4096)).collect();
            let m = MosaicView::new(&data, w, h, w, 12, 100, 4000).unwrap();
            for method in METHODS {
                for denoise in DENOISERS {
                    let cfg = DemosaicConfig {
                        method,
                        denoise,
                        ..Default::default()
                    };
                    let want = reference::demosaic(&m, tile, &cfg).unwrap();
                    for isa in Isa::all_supported() {
                        for threads in [1, 2] {
                            let cfg = DemosaicConfig {
                                isa,
                                threads,
                                ..cfg
                            };
                            let got = run(w, h, &data, tile, cfg, 100, 4000);
                            for c in Channel::ALL {
                                let (g, r) = (got.plane(c).data(), want.plane(c).data());
                                if let Some(i) = (0..g.len()).find(|&i| g[i] != r[i]) {
                                    panic!(
                                        "{w}x{h} {name} {method:?} {denoise:?} {isa} t{threads} {c:?}: \
                                         pixel ({}, {}) is {} but the reference says {}",
                                        i % w, i / w, g[i], r[i]
                                    );
                                }
                            }
                        }
                    }
                }
            }
        }
    }
}

/// The fused method's runs (one per thread, each band by band with its own halo rows of the
/// filtered mosaic and P_high) against the per-pixel reference on frames of several bands per
/// run, on every ISA and 1-4 threads: all four planes bit for bit, on the second of two
/// different mosaics (the resuming rings must forget the first). Heights where the runs end
/// mid-band and mid-tile, and one where a run is shorter than the halo.
#[test]
fn runs_on_every_thread_count_equal_the_per_pixel_reference() {
    for (w, h) in [(72, 400), (68, 268), (40, 12)] {
        for name in ["SCF1WGWR", "RGBP"] {
            let tile = CfaTile::parse(name).unwrap();
            let mut rng = Rng::new((w * h) as u64 + 7);
            let first: Vec<u16> = (0..w * h).map(|_| rng.below(4096)).collect();
            let data: Vec<u16> = (0..w * h).map(|_| rng.below(4096)).collect();
            let m0 = MosaicView::new(&first, w, h, w, 12, 100, 4000).unwrap();
            let m = MosaicView::new(&data, w, h, w, 12, 100, 4000).unwrap();
            for denoise in [Denoise::Impulse, Denoise::None] {
                let cfg = DemosaicConfig {
                    denoise,
                    ..Default::default()
                };
                let want = reference::demosaic(&m, tile, &cfg).unwrap();
                for isa in Isa::all_supported() {
                    for threads in 1..=4 {
                        let cfg = DemosaicConfig {
                            isa,
                            threads,
                            ..cfg
                        };
                        let mut d = Demosaicer::new(w, h, tile, cfg).unwrap();
                        let mut got = Rgbp::new(w, h);
                        d.process(&m0, &mut got).unwrap();
                        d.process(&m, &mut got).unwrap();
                        for c in Channel::ALL {
                            let (g, r) = (got.plane(c).data(), want.plane(c).data());
                            if let Some(i) = (0..g.len()).find(|&i| g[i] != r[i]) {
                                panic!(
                                    "{w}x{h} {name} {denoise:?} {isa} t{threads} {c:?}: \
                                     pixel ({}, {}) is {} but the reference says {}",
                                    i % w,
                                    i / w,
                                    g[i],
                                    r[i]
                                );
                            }
                        }
                    }
                }
            }
        }
    }
}

/// The horizontal sums run in u16 lanes only where they cannot overflow (12-bit data above);
/// 14-bit data takes the u16 path at reach 1 and the u32 path at reach 2, 16-bit data the u32
/// path everywhere. Both must still be the reference's bits.
#[test]
fn wide_samples_equal_the_per_pixel_reference_on_both_sum_widths() {
    let (w, h) = (132, 36);
    // The last case has samples of 65535 above black, the one range where the normalisation's
    // cap at 65535 can bite (the kernels keep it only for `max == 65535`).
    for (bits, black, white) in [(14u8, 200u16, 16383u16), (16, 1000, 65535), (16, 0, 65535)] {
        for name in ["SCF1WGWR", "RGBP"] {
            let tile = CfaTile::parse(name).unwrap();
            let mut rng = Rng::new(bits as u64);
            let top = 1u32 << bits;
            let data: Vec<u16> = (0..w * h).map(|_| rng.below(top)).collect();
            let m = MosaicView::new(&data, w, h, w, bits, black, white).unwrap();
            for denoise in DENOISERS {
                let cfg = DemosaicConfig {
                    denoise,
                    ..Default::default()
                };
                let want = reference::demosaic(&m, tile, &cfg).unwrap();
                for isa in Isa::all_supported() {
                    let cfg = DemosaicConfig { isa, ..cfg };
                    let mut d = Demosaicer::new(w, h, tile, cfg).unwrap();
                    let mut got = Rgbp::new(w, h);
                    d.process(&m, &mut got).unwrap();
                    for c in Channel::ALL {
                        let (g, r) = (got.plane(c).data(), want.plane(c).data());
                        if let Some(i) = (0..g.len()).find(|&i| g[i] != r[i]) {
                            panic!(
                                "{bits}-bit {name} {denoise:?} {isa} {c:?}: pixel ({}, {}) is {} \
                                 but the reference says {}",
                                i % w,
                                i / w,
                                g[i],
                                r[i]
                            );
                        }
                    }
                }
            }
        }
    }
}

/// Saturated 16-bit mosaics (black 0, white 65535): the only samples whose normalised sums reach
/// the cap at 65535, which the fast kernels keep for `max == 65535` alone. Every ISA must give
/// the reference's bits.
#[test]
fn saturated_16_bit_mosaics_equal_the_per_pixel_reference() {
    let (w, h) = (68, 20);
    let mut rng = Rng::new(16);
    let patterns: Vec<Vec<u16>> = vec![
        vec![65535; w * h],
        (0..w * h).map(|_| 65535 - rng.below(3)).collect(),
        (0..w * h).map(|_| rng.below(2) * 65535).collect(),
    ];
    for data in &patterns {
        let m = MosaicView::new(data, w, h, w, 16, 0, 65535).unwrap();
        for denoise in DENOISERS {
            let cfg = DemosaicConfig {
                denoise,
                ..Default::default()
            };
            let want = reference::demosaic(&m, CfaTile::default(), &cfg).unwrap();
            for isa in Isa::all_supported() {
                let cfg = DemosaicConfig { isa, ..cfg };
                let mut d = Demosaicer::new(w, h, CfaTile::default(), cfg).unwrap();
                let mut got = Rgbp::new(w, h);
                d.process(&m, &mut got).unwrap();
                for c in Channel::ALL {
                    assert_eq!(
                        got.plane(c).data(),
                        want.plane(c).data(),
                        "{denoise:?} {isa} {c:?}"
                    );
                }
            }
        }
    }
}

#[test]
fn outputs_stay_in_range_on_extreme_mosaics() {
    let (w, h) = (36, 20);
    let tile = CfaTile::default();
    let mut rng = Rng::new(7);
    let patterns: Vec<Vec<u16>> = vec![
        vec![0; w * h],
        vec![4095; w * h],
        (0..w * h)
            .map(|i| if i % 2 == 0 { 4095 } else { 0 })
            .collect(),
        (0..w * h).map(|_| rng.below(2) * 4095).collect(),
        (0..w * h)
            .map(|i| if i == w * 10 + 17 { 4095 } else { 0 })
            .collect(),
    ];
    for data in &patterns {
        for method in METHODS {
            for denoise in DENOISERS {
                let cfg = DemosaicConfig {
                    method,
                    denoise,
                    ..Default::default()
                };
                let out = run(w, h, data, tile, cfg, 0, 4095);
                for c in Channel::ALL {
                    assert!(
                        out.plane(c).data().iter().all(|&v| v <= 4095),
                        "{method:?} {denoise:?} {c:?}"
                    );
                }
            }
        }
    }
}

#[test]
fn a_single_hot_pixel_is_removed_by_both_denoisers_but_not_by_none() {
    let (w, h) = (32, 32);
    let tile = CfaTile::default();
    let mut data = vec![500u16; w * h];
    data[16 * w + 16] = 4095; // a P site (x + y even)
    for (denoise, removed) in [
        (Denoise::Impulse, true),
        (Denoise::Median7, true),
        (Denoise::None, false),
    ] {
        let cfg = DemosaicConfig {
            denoise,
            ..Default::default()
        };
        let out = run(w, h, &data, tile, cfg, 0, 4095);
        let p = out.plane(Channel::P).data();
        let max = *p.iter().max().unwrap();
        assert_eq!(max == 500, removed, "{denoise:?}: max P {max}");
    }
}

#[test]
fn bad_geometry_is_an_error_not_a_panic() {
    let tile = CfaTile::default();
    let e = Demosaicer::new(30, 24, tile, DemosaicConfig::default())
        .err()
        .unwrap();
    assert!(
        e.to_string().contains("whole number of 4x4 CFA tiles"),
        "{e}"
    );
    assert!(Demosaicer::new(0, 0, tile, DemosaicConfig::default()).is_err());
    let mut d = Demosaicer::new(16, 16, tile, DemosaicConfig::default()).unwrap();
    let data = vec![0u16; 32 * 16];
    let m = MosaicView::packed(&data, 32, 16, 12).unwrap();
    let mut out = Rgbp::new(16, 16);
    assert!(d
        .process(&m, &mut out)
        .unwrap_err()
        .to_string()
        .contains("made for 16x16"));
}

/// FNV-1a over the output planes of a fixed mosaic: the same number on x86_64 and aarch64 (CI
/// runs this test on both), for every instruction set.
#[test]
fn fixed_demosaic_checksum_is_the_same_on_every_architecture() {
    let (w, h) = (64, 48);
    let mut rng = Rng::new(2024);
    let data: Vec<u16> = (0..w * h).map(|_| rng.below(4096)).collect();
    let mut sums = Vec::new();
    for denoise in DENOISERS {
        for isa in Isa::all_supported() {
            let cfg = DemosaicConfig {
                denoise,
                isa,
                ..Default::default()
            };
            let out = run(w, h, &data, CfaTile::default(), cfg, 64, 4095);
            let mut hash = 0xcbf2_9ce4_8422_2325u64;
            for c in Channel::ALL {
                for &v in out.plane(c).data() {
                    for b in v.to_le_bytes() {
                        hash = (hash ^ b as u64).wrapping_mul(0x100_0000_01b3);
                    }
                }
            }
            sums.push((denoise, isa, hash));
        }
    }
    println!("{sums:x?}");
    for &(denoise, isa, hash) in &sums {
        let want = match denoise {
            Denoise::Impulse => 0xfdfd_9fd4_9de3_2b02,
            Denoise::Median7 => 0xe1ed_774d_1754_ae45,
            Denoise::None => 0xff3d_d8b8_a6ae_50bd,
        };
        assert_eq!(hash, want, "{denoise:?} {isa}: {hash:#x}");
    }
}

/// CPU time of this thread in ns (`/proc/thread-self/schedstat`; wall time elsewhere): a figure
/// that stays meaningful on a loaded machine, unlike wall time.
fn thread_cpu_ns(wall: std::time::Instant) -> f64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse::<f64>().ok())
        .unwrap_or_else(|| wall.elapsed().as_nanos() as f64)
}

#[test]
#[ignore = "timing; run with --ignored --nocapture (criterion: cargo bench --bench demosaic)"]
fn speed_on_a_1320x736_frame_one_thread() {
    let (w, h) = (1320, 736);
    let mut rng = Rng::new(5);
    let data: Vec<u16> = (0..w * h).map(|_| rng.below(4096)).collect();
    let m = MosaicView::new(&data, w, h, w, 12, 64, 4095).unwrap();
    let wall = std::time::Instant::now();
    for denoise in DENOISERS {
        for isa in Isa::all_supported() {
            let cfg = DemosaicConfig {
                denoise,
                isa,
                ..Default::default()
            };
            let mut d = Demosaicer::new(w, h, CfaTile::default(), cfg).unwrap();
            let mut out = Rgbp::new(w, h);
            d.process(&m, &mut out).unwrap();
            let reps = if isa == Isa::Scalar { 3 } else { 30 };
            let t = thread_cpu_ns(wall);
            for _ in 0..reps {
                d.process(&m, &mut out).unwrap();
            }
            let ms = (thread_cpu_ns(wall) - t) / reps as f64 * 1e-6;
            println!("demosaic {denoise:?} {isa}: {ms:.2} ms per frame (thread CPU time)");
        }
    }
}

#[test]
#[ignore = "timing; run with --ignored --nocapture (criterion: cargo bench --bench demosaic)"]
fn speed_on_a_1320x736_frame_all_threads() {
    // The least wall time of many frames: interference from other processes only adds time,
    // so the minimum is the figure a quiet machine gives.
    let (w, h) = (1320, 736);
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let mut rng = Rng::new(5);
    let data: Vec<u16> = (0..w * h).map(|_| rng.below(4096)).collect();
    let m = MosaicView::new(&data, w, h, w, 12, 64, 4095).unwrap();
    for denoise in DENOISERS {
        for t in [1, threads] {
            let cfg = DemosaicConfig {
                denoise,
                threads: t,
                ..Default::default()
            };
            let mut d = Demosaicer::new(w, h, CfaTile::default(), cfg).unwrap();
            let mut out = Rgbp::new(w, h);
            let mut times: Vec<f64> = (0..60)
                .map(|_| {
                    let t0 = std::time::Instant::now();
                    d.process(&m, &mut out).unwrap();
                    t0.elapsed().as_secs_f64() * 1e3
                })
                .collect();
            times.sort_by(f64::total_cmp);
            println!(
                "demosaic {denoise:?} {} threads {t}: min {:.2} ms, median {:.2} ms (wall)",
                Isa::detect(),
                times[0],
                times[30]
            );
        }
    }
}

/// Two default demosaics of a 1320x736 frame and nothing else, for instruction counts of the
/// stage alone without building the `mesopic` binary: `valgrind --tool=callgrind
/// --toggle-collect='*Demosaicer::process*' <test binary> --ignored --exact
/// demosaic::tests::instruction_probe_1320x736`, then the count over 2 x 1320 x 736 pixels.
/// (`tools/bench/callgrind.sh` remains the reference figure, inside the whole frame.)
#[test]
#[ignore = "for callgrind; does no timing and checks nothing"]
fn instruction_probe_1320x736() {
    let (w, h) = (1320, 736);
    let mut rng = Rng::new(5);
    let data: Vec<u16> = (0..w * h).map(|_| rng.below(4096)).collect();
    let m = MosaicView::new(&data, w, h, w, 12, 64, 4095).unwrap();
    let mut d = Demosaicer::new(w, h, CfaTile::default(), DemosaicConfig::default()).unwrap();
    let mut out = Rgbp::new(w, h);
    for _ in 0..2 {
        d.process(&m, &mut out).unwrap();
    }
}

/// The impulse filter alone against `impulse_pixel` on every ISA, at the widths where the AVX2
/// phase kernel's blocks meet its edges differently: 68 (a phase row of 17 tiles, the two
/// edge blocks overlapping), 72, 132 (an overlapping middle block), 136 and 200, and heights
/// of one to five tiles (the top and bottom rows lose neighbour rows), with hot and dead
/// samples in the border columns and rows.
#[test]
fn impulse_rows_equal_impulse_pixel_at_every_width_and_height() {
    use impulse::{impulse_pixel, impulse_rows, ImpulseRows, ImpulseScratch};
    for name in ["SCF1WGWR", "SCF1WBWG", "SCF1WGWB", "SCF1WRWG", "RGBP"] {
        let tile = CfaTile::parse(name).unwrap();
        let layout = layout::Layout::new(tile).unwrap();
        for (w, h) in [
            (68, 4),
            (68, 20),
            (72, 8),
            (132, 12),
            (136, 16),
            (200, 20),
            (64, 8),
        ] {
            let mut rng = Rng::new((w * 31 + h) as u64);
            let mut data: Vec<u16> = (0..w * h).map(|_| rng.below(4096)).collect();
            for (i, v) in data.iter_mut().enumerate() {
                let (x, y) = (i % w, i / w);
                let edge = x < 5 || x + 5 >= w || y < 5 || y + 5 >= h;
                if edge && rng.below(6) == 0 {
                    *v = if rng.below(2) == 0 { 4095 } else { 0 };
                }
            }
            let m = MosaicView::new(&data, w, h, w, 12, 64, 4000).unwrap();
            let want: Vec<u16> = (0..w * h)
                .map(|i| impulse_pixel(&m, &layout, true, i % w, i / w))
                .collect();
            let table = ImpulseRows::new(&layout, w);
            let mut scratch = ImpulseScratch::new(&table);
            for isa in Isa::all_supported() {
                // All rows at once, then in two calls (the ring is refilled at each).
                for split in [h, h / 2] {
                    let mut got = vec![1u16; w * h];
                    let (top, bottom) = got.split_at_mut(split * w);
                    impulse_rows(isa, &m, &layout, &table, true, 0..split, top, &mut scratch);
                    let rest = split..h;
                    impulse_rows(isa, &m, &layout, &table, true, rest, bottom, &mut scratch);
                    if let Some(i) = (0..w * h).find(|&i| got[i] != want[i]) {
                        panic!(
                            "{name} {w}x{h} {isa} split {split}: ({}, {}) is {}, reference {}",
                            i % w,
                            i / w,
                            got[i],
                            want[i]
                        );
                    }
                }
            }
        }
    }
}

/// The demosaic alone at 1920x1080 for callgrind's cache simulation (memory traffic per frame):
/// `MESOPIC_PROBE_THREADS` threads (default 2), `MESOPIC_PROBE_FRAMES` frames (default 3); the
/// traffic of a frame is the difference of two runs with different frame counts.
#[test]
#[ignore = "for callgrind --cache-sim; does no timing and checks nothing"]
fn traffic_probe_1920x1080() {
    let env = |name: &str, default: usize| {
        std::env::var(name)
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(default)
    };
    let (threads, frames) = (
        env("MESOPIC_PROBE_THREADS", 2),
        env("MESOPIC_PROBE_FRAMES", 3),
    );
    let (w, h) = (1920, 1080);
    let mut rng = Rng::new(5);
    let data: Vec<u16> = (0..w * h).map(|_| rng.below(4096)).collect();
    let m = MosaicView::new(&data, w, h, w, 12, 64, 4095).unwrap();
    let cfg = DemosaicConfig {
        threads,
        ..Default::default()
    };
    let mut d = Demosaicer::new(w, h, CfaTile::default(), cfg).unwrap();
    let mut out = Rgbp::new(w, h);
    for _ in 0..frames {
        d.process(&m, &mut out).unwrap();
    }
}

/// The pipeline pushes the demosaic's planes into the exposure window with the bound `white -
/// black` (`ExposureWindow::push_swap_bounded`), and the merge then skips its per-sample clamp
/// to `max_dn`: every output sample must be at most that, on every ISA, method and denoiser.
#[test]
fn every_output_sample_is_at_most_white_minus_black() {
    let (w, h) = (68, 20);
    for (bits, black, white) in [(12u8, 64u16, 4095u16), (16, 1000, 65535)] {
        let mut rng = Rng::new(u64::from(bits) + 7);
        let top = 1u32 << bits;
        // Uniform noise, and a quarter of the samples at the white level (bright edges are
        // where the ratio restore overshoots most).
        let data: Vec<u16> = (0..w * h)
            .map(|_| {
                if rng.below(4) == 0 {
                    white
                } else {
                    rng.below(top)
                }
            })
            .collect();
        let m = MosaicView::new(&data, w, h, w, bits, black, white).unwrap();
        let max = white - black;
        for method in [Method::Paper, Method::Bilinear] {
            for denoise in DENOISERS {
                for isa in Isa::all_supported() {
                    let cfg = DemosaicConfig {
                        method,
                        denoise,
                        isa,
                        ..Default::default()
                    };
                    let tile = CfaTile::parse("SCF1WGWR").unwrap();
                    let mut d = Demosaicer::new(w, h, tile, cfg).unwrap();
                    let mut got = Rgbp::new(w, h);
                    d.process(&m, &mut got).unwrap();
                    for c in Channel::ALL {
                        let most = got.plane(c).data().iter().copied().max().unwrap();
                        assert!(
                            most <= max,
                            "{bits}-bit {method:?} {denoise:?} {isa} {c:?}: {most} > {max}"
                        );
                    }
                }
            }
        }
    }
}
