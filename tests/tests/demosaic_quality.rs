//! Demosaic quality on known full-resolution RGBP scenes (issue 2, item 6): each scene is
//! mosaicked through the default tile (SCF1WGWR), demosaicked, and compared with its truth.
//! The tests check that:
//! - a smooth scene comes back almost exactly, for both methods and all three denoisers;
//! - the default impulse filter leaves a clean 1 px line (4 orientations) untouched;
//! - on a 1320 x 736 resolution chart (12 bit, black level 64; a printed chart's proportions:
//!   mostly paper, compact line groups, text, a Siemens star, slanted edges, colour patches and
//!   colour-on-colour edges, see `resolution_chart`) the impulse filter costs under 0.5 dB on
//!   the clean chart; under 1% salt-and-pepper it stays within 3 dB of its clean result and
//!   6 dB above no denoiser, and the paper's 7x7 median 3 dB above no denoiser, for both
//!   methods;
//! - the paper's ratio restore has at most a third of the bilinear baseline's chroma error
//!   within 3 px of the chart's edges.
//!
//! PSNR is over all four planes, peak = white - black = 4031 DN, leaving out a 4-pixel border
//! ([`BORDER`]), always over the whole chart. Run with `--nocapture` to see the measured numbers
//! (they are printed anyway): the PSNR of every method and denoiser on the clean and the noisy
//! chart, and each chart element's share of the squared error (where the dB are lost).

use mesopic_pipeline::demosaic::{DemosaicConfig, Demosaicer, Denoise, Method};
use mesopic_pipeline::{CfaTile, MosaicView, Rgbp};
use mesopic_tests::scenes::{
    chroma_error, edge_band, error_by_element, mosaic, psnr, resolution_chart, salt_and_pepper,
    smooth_scene, BIT_DEPTH, BLACK, CHART_ELEMENTS, CHART_HEIGHT, CHART_WIDTH, PEAK, WHITE,
};
use std::sync::OnceLock;

/// Pixels left out on every side of the PSNR and chroma measures: the border uses clamped
/// windows (tents reach 2 px, the median 3 px), a different algorithm from the interior's.
const BORDER: usize = 4;
/// Half-width of the band around truth edges in which chroma error is measured (the task's
/// "within 3 px of an edge": the tents of R and B reach 2 px, so errors spread about that far).
const BAND_RADIUS: usize = 3;
/// Fraction of photosites hit by salt-and-pepper noise: the task's 1%.
const IMPULSE_FRACTION: f64 = 0.01;
/// Seed of the impulse positions: any fixed number, so every run sees the same noise.
const IMPULSE_SEED: u64 = 0x5EED_2024;

const METHODS: [Method; 2] = [Method::Paper, Method::Bilinear];
const DENOISERS: [Denoise; 3] = [Denoise::Impulse, Denoise::Median7, Denoise::None];

/// Demosaics a packed 12-bit mosaic with black level [`BLACK`] through the default tile.
fn demosaic(raw: &[u16], w: usize, h: usize, method: Method, denoise: Denoise) -> Rgbp<u16> {
    let view = MosaicView::new(raw, w, h, w, BIT_DEPTH, BLACK, WHITE).expect("valid mosaic");
    let cfg = DemosaicConfig {
        method,
        denoise,
        threads: 1,
        ..Default::default()
    };
    let mut d = Demosaicer::new(w, h, CfaTile::default(), cfg).expect("valid demosaicer");
    let mut out = Rgbp::new(w, h);
    d.process(&view, &mut out).expect("matching sizes");
    out
}

/// The chart, its clean and noisy mosaics, and every method and denoiser's output on both.
struct Chart {
    truth: Rgbp<u16>,
    impulses: usize,
    /// `(method, denoise, noisy, output)` for every combination.
    outputs: Vec<(Method, Denoise, bool, Rgbp<u16>)>,
}

impl Chart {
    fn out(&self, method: Method, denoise: Denoise, noisy: bool) -> &Rgbp<u16> {
        let found = self
            .outputs
            .iter()
            .find(|(m, d, n, _)| (*m, *d, *n) == (method, denoise, noisy));
        &found.expect("every combination is computed").3
    }
    fn psnr(&self, method: Method, denoise: Denoise, noisy: bool) -> f64 {
        psnr(self.out(method, denoise, noisy), &self.truth, PEAK, BORDER).expect("same size")
    }
}

/// Computed once and shared by the chart tests (12 demosaics of 1320 x 736).
fn chart() -> &'static Chart {
    static CHART: OnceLock<Chart> = OnceLock::new();
    CHART.get_or_init(|| {
        let (w, h) = (CHART_WIDTH, CHART_HEIGHT);
        let truth = resolution_chart();
        let clean = mosaic(&truth, &CfaTile::default(), BLACK, WHITE);
        let mut noisy = clean.clone();
        let impulses = salt_and_pepper(&mut noisy, IMPULSE_FRACTION, WHITE, IMPULSE_SEED)
            .expect("valid fraction");
        let mut outputs = Vec::new();
        for method in METHODS {
            for denoise in DENOISERS {
                for (is_noisy, raw) in [(false, &clean), (true, &noisy)] {
                    outputs.push((
                        method,
                        denoise,
                        is_noisy,
                        demosaic(raw, w, h, method, denoise),
                    ));
                }
            }
        }
        let chart = Chart {
            truth,
            impulses,
            outputs,
        };
        println!(
            "resolution chart {w}x{h}, 12 bit, black {BLACK}; PSNR over R,G,B,P, peak {PEAK}, \
             border {BORDER} px, whole chart"
        );
        println!(
            "salt-and-pepper: {} of {} photosites ({:.3}%)",
            impulses,
            w * h,
            100.0 * impulses as f64 / (w * h) as f64
        );
        println!(
            "{:<9} {:<8} {:>10} {:>10}",
            "method", "denoise", "clean dB", "noisy dB"
        );
        for method in METHODS {
            for denoise in DENOISERS {
                println!(
                    "{:<9} {:<8} {:>10.2} {:>10.2}",
                    format!("{method:?}"),
                    format!("{denoise:?}"),
                    chart.psnr(method, denoise, false),
                    chart.psnr(method, denoise, true)
                );
            }
        }
        chart.print_error_by_element();
        chart
    })
}

impl Chart {
    /// Prints, for the clean and the noisy chart, each element's area and its share of the
    /// whole-chart MSE (DN^2) for every method and denoiser; the shares add up to the MSE.
    fn print_error_by_element(&self) {
        let area = (CHART_WIDTH * CHART_HEIGHT) as f64;
        let combos: Vec<(Method, Denoise)> = METHODS
            .iter()
            .flat_map(|&m| DENOISERS.iter().map(move |&d| (m, d)))
            .collect();
        for noisy in [false, true] {
            let shares: Vec<Vec<f64>> = combos
                .iter()
                .map(|&(m, d)| {
                    error_by_element(self.out(m, d, noisy), &self.truth, &CHART_ELEMENTS, BORDER)
                        .expect("same size")
                })
                .collect();
            let chart = if noisy { "noisy" } else { "clean" };
            print!(
                "MSE share (DN^2), {chart} chart: {:<33} {:>6}",
                "element", "area%"
            );
            for (m, d) in &combos {
                print!(" {:>9}", format!("{}-{d:?}", &format!("{m:?}")[..1]));
            }
            println!();
            let names = CHART_ELEMENTS.iter().map(|e| (e.name, Some(e.bbox)));
            for (k, (name, bbox)) in names.chain([("paper (the rest)", None)]).enumerate() {
                let a = match bbox {
                    Some([x0, y0, x1, y1]) => ((x1 - x0) * (y1 - y0)) as f64 / area,
                    None => {
                        1.0 - CHART_ELEMENTS
                            .iter()
                            .map(|e| {
                                let [x0, y0, x1, y1] = e.bbox;
                                ((x1 - x0) * (y1 - y0)) as f64 / area
                            })
                            .sum::<f64>()
                    }
                };
                print!("{:<31} {:<33} {:>6.2}", "", name, 100.0 * a);
                for s in &shares {
                    print!(" {:>9.0}", s[k]);
                }
                println!();
            }
            print!("{:<31} {:<33} {:>6}", "", "whole chart (MSE)", "100");
            for s in &shares {
                print!(" {:>9.0}", s.iter().sum::<f64>());
            }
            println!();
        }
    }
}

/// Measured: paper 73.8 dB (impulse, none) and 74.9 dB (median7), bilinear 72.4 dB and
/// 76.3 dB: an RMS error of about 1 DN, the rounding of the interpolation and the curvature of
/// the blobs. Also measured: the output compared with the truth shifted by one pixel gives
/// 66.7 dB, and a mosaic of another SCF1 phase demosaicked as SCF1WGWR 19.7-20.2 dB.
#[test]
fn smooth_scene_comes_back_with_high_psnr_for_every_method_and_denoiser() {
    // Why 70 dB: 2.4 dB below the worst measured result, 3.3 dB above a one-pixel
    // misalignment, and far above the task's 40 dB.
    const FLOOR_DB: f64 = 70.0;
    let (w, h) = (CHART_WIDTH, CHART_HEIGHT);
    let truth = smooth_scene(w, h);
    let raw = mosaic(&truth, &CfaTile::default(), BLACK, WHITE);
    let mut failures = Vec::new();
    for method in METHODS {
        for denoise in DENOISERS {
            let out = demosaic(&raw, w, h, method, denoise);
            let db = psnr(&out, &truth, PEAK, BORDER).unwrap();
            println!("smooth scene {w}x{h}: {method:?} {denoise:?}: PSNR {db:.2} dB");
            if db <= FLOOR_DB {
                failures.push(format!("{method:?} {denoise:?}: {db:.2} dB"));
            }
        }
    }
    assert!(
        failures.is_empty(),
        "smooth scene at or below {FLOOR_DB} dB: {failures:?}"
    );
}

/// The impulse filter's promise (its module docs: "a fine line or an edge, which its
/// neighbours share, passes unchanged"), on the smallest case: a 1 px line of 3000 DN on
/// 1000 DN, with no impulse anywhere, must come out exactly as with no denoiser, in every
/// orientation.
#[test]
fn impulse_filter_leaves_a_clean_one_pixel_line_unchanged() {
    // Why 32 x 32: eight tiles, so the line's middle is far from the clamped border.
    let (w, h) = (32, 32);
    let mut failures = Vec::new();
    for (name, on_line) in [
        (
            "vertical",
            (|x: usize, _y: usize| x == 15) as fn(usize, usize) -> bool,
        ),
        ("horizontal", |_x, y| y == 15),
        ("diagonal", |x, y| x == y),
        ("anti-diagonal", |x, y| x + y == 31),
    ] {
        let raw: Vec<u16> = (0..w * h)
            .map(|i| BLACK + if on_line(i % w, i / w) { 3000 } else { 1000 })
            .collect();
        for method in METHODS {
            let none = demosaic(&raw, w, h, method, Denoise::None);
            let imp = demosaic(&raw, w, h, method, Denoise::Impulse);
            // Largest change the filter made to any interior sample (4 px border left out).
            let mut worst = (0u16, 0, 0, 'P');
            for c in mesopic_pipeline::Channel::ALL {
                for y in BORDER..h - BORDER {
                    for x in BORDER..w - BORDER {
                        let d = none.plane(c).row(y)[x].abs_diff(imp.plane(c).row(y)[x]);
                        if d > worst.0 {
                            worst = (d, x, y, c.letter());
                        }
                    }
                }
            }
            println!("1 px {name} line, {method:?}: impulse vs none: largest change {} DN at ({}, {}) in {}", worst.0, worst.1, worst.2, worst.3);
            if worst.0 != 0 {
                failures.push(format!(
                    "{name} {method:?}: {} DN at ({}, {}) in {}",
                    worst.0, worst.1, worst.2, worst.3
                ));
            }
        }
    }
    assert!(
        failures.is_empty(),
        "the impulse filter changes a clean 1 px line: {failures:?}"
    );
}

/// Measured on the clean chart: paper 38.26 dB (impulse), 38.30 dB (none), 32.06 dB (median7);
/// bilinear 34.91, 34.94 and 32.10 dB. The impulse filter costs 0.04 and 0.02 dB, the median
/// 6.2 and 2.8 dB (it erases every stroke under 4 px: text, line groups, the star's centre).
#[test]
fn impulse_filter_costs_under_half_a_db_on_the_clean_chart() {
    let c = chart();
    let mut failures = Vec::new();
    for method in METHODS {
        let (imp, none) = (
            c.psnr(method, Denoise::Impulse, false),
            c.psnr(method, Denoise::None, false),
        );
        let med = c.psnr(method, Denoise::Median7, false);
        println!(
            "clean chart, {method:?}: impulse {imp:.2} dB, none {none:.2} dB (cost {:.2} dB); \
             median7 {med:.2} dB (cost {:.2} dB)",
            none - imp,
            none - med
        );
        // Why 0.5 dB: the task's bound on the default denoiser's loss of fine detail.
        if none - imp >= 0.5 {
            failures.push(format!("{method:?}: {:.2} dB", none - imp));
        }
    }
    assert!(
        failures.is_empty(),
        "the impulse filter costs 0.5 dB or more on the clean chart: {failures:?}"
    );
}

/// Measured under 1% salt-and-pepper (9753 photosites): paper impulse 36.14 dB (2.12 dB below
/// clean), median7 31.82 dB, none 26.92 dB: +9.22 and +4.90 dB over none. Bilinear 34.07 dB
/// (0.84 dB below clean), 31.85 dB, 27.72 dB: +6.35 and +4.13 dB. What survives the impulse
/// filter (1091 of paper's 3952 DN^2 is on plain paper) is impulses whose same-colour
/// neighbours were hit too, so a chart that came back much cleaner than about 40 dB would
/// miss the 3 dB bound for the paper method, and one much busier than this would miss the
/// 6 dB bound for bilinear.
#[test]
fn salt_and_pepper_is_removed_by_the_impulse_filter_and_the_median() {
    let c = chart();
    assert!(c.impulses > 0);
    let mut failures = Vec::new();
    for method in METHODS {
        let clean = c.psnr(method, Denoise::Impulse, false);
        let imp = c.psnr(method, Denoise::Impulse, true);
        let med = c.psnr(method, Denoise::Median7, true);
        let none = c.psnr(method, Denoise::None, true);
        // No denoiser can beat the clean chart without one: the ceiling of any "better than
        // none" margin is the clean None result over the noisy one.
        let ceiling = c.psnr(method, Denoise::None, false) - none;
        println!(
            "1% salt-and-pepper, {method:?}: impulse {imp:.2} dB (clean {clean:.2}, loss {:.2}), \
             median7 {med:.2} dB, none {none:.2} dB; impulse - none {:+.2} dB, median7 - none \
             {:+.2} dB (removing every impulse exactly: {ceiling:+.2} dB)",
            clean - imp,
            imp - none,
            med - none
        );
        // Why these bounds: the task's (default within 3 dB of clean and 6 dB above none;
        // median7 at least 3 dB above none).
        if clean - imp > 3.0 {
            failures.push(format!(
                "{method:?}: impulse loses {:.2} dB to the noise",
                clean - imp
            ));
        }
        if imp - none < 6.0 {
            failures.push(format!(
                "{method:?}: impulse only {:+.2} dB over none",
                imp - none
            ));
        }
        if med - none < 3.0 {
            failures.push(format!(
                "{method:?}: median7 only {:+.2} dB over none",
                med - none
            ));
        }
    }
    assert!(
        failures.is_empty(),
        "salt-and-pepper bounds missed: {failures:?}"
    );
}

/// Measured (impulse): paper 0.1662, bilinear 0.5381 (ratio 0.309) over the 48507 pixels within
/// 3 px of an edge. The ratio restore removes most of bilinear's false colour at black-and-white
/// detail (ratios 0.15-0.25 in the line groups, text and star) but cannot sharpen an edge
/// between two colours (ratio about 0.9 at the patches and colour-on-colour edges).
#[test]
fn paper_method_has_a_third_of_the_baselines_chroma_error_near_edges() {
    let c = chart();
    let band = edge_band(&c.truth, BAND_RADIUS, BORDER).unwrap();
    let n = band.data().iter().filter(|&&b| b).count();
    println!(
        "edge band: {n} pixels ({:.1}% of the chart) within {BAND_RADIUS} px of an edge",
        100.0 * n as f64 / band.data().len() as f64
    );
    for denoise in DENOISERS {
        let paper = chroma_error(c.out(Method::Paper, denoise, false), &c.truth, &band).unwrap();
        let bilinear =
            chroma_error(c.out(Method::Bilinear, denoise, false), &c.truth, &band).unwrap();
        println!(
            "chroma error near edges, {denoise:?}: paper {paper:.4}, bilinear {bilinear:.4} \
             (ratio {:.3})",
            paper / bilinear
        );
        if denoise == Denoise::default() {
            // Why a third: the task's bound, for the default configuration.
            assert!(
                paper <= bilinear / 3.0,
                "paper chroma error {paper:.4} is more than a third of bilinear's {bilinear:.4}"
            );
        }
    }
}
