//! Camera response recovery, Debevec & Malik 1997 (paper 3.3, model.md section 2): from a
//! bracket of a static scene (the same pixels at several exposure times), solve for the log
//! inverse response `g(Z) = ln(E dt)` and each sampled pixel's log irradiance `ln E`, in the
//! least-squares sense, with hat weights and a second-derivative smoothness term.
//!
//! For 8-16 bit data the unknown curve is not solved at every code value: `g` is solved at `K`
//! evenly spaced nodes over `black_level..=white_level` and is piecewise linear between them
//! (each observation constrains its two neighbouring nodes). The per-pixel unknowns are
//! eliminated analytically (Schur complement of the normal equations: each `ln E_i` touches
//! only its own rows), leaving a dense K x K system. The result is made monotonic and
//! returned as a LUT from raw code to linear value in "DN above black" units, normalised so
//! that the middle code `(black + white) / 2` maps to `middle - black` (a linear sensor gives
//! `Z - black`).

use crate::error::CalibrationError;
use crate::format::ResponseLut;
use crate::linalg::solve_dense;
use mesopic_pipeline::{CfaTile, Channel};

/// Parameters of the response fit.
#[derive(Debug, Clone, PartialEq)]
pub struct ResponseParams {
    /// Bits per raw sample, 8..=16.
    pub bit_depth: u32,
    /// Raw value of no light: hat weight 0 at and below it.
    pub black_level: u16,
    /// Saturation: hat weight 0 at and above it.
    pub white_level: u16,
    /// Number of nodes K at which `g` is solved.
    pub nodes: usize,
    /// Smoothness weight lambda (see [`recover_response`] for its normalisation).
    pub lambda: f64,
    /// Number of pixels sampled from the images.
    pub samples: usize,
    /// Number of entries of the returned LUT (evenly spaced codes 0..=2^bit_depth - 1).
    pub lut_entries: usize,
}

impl ResponseParams {
    /// Defaults for a sensor with `bit_depth` bits, black 0 and white at full scale: 64 nodes
    /// (piecewise-linear interpolation error of a gamma-2.2 curve below 1% over the
    /// well-exposed range), lambda 10 (the CLI's default), 1000 pixels (Debevec & Malik need
    /// N (P - 1) > K; this is plenty for K = 64 with any P >= 2), and a 256-entry LUT.
    pub fn new(bit_depth: u32) -> ResponseParams {
        let max = if (1..=16).contains(&bit_depth) {
            (1u32 << bit_depth) - 1
        } else {
            65535
        };
        ResponseParams {
            bit_depth,
            black_level: 0,
            white_level: max as u16,
            nodes: 64,
            lambda: 10.0,
            samples: 1000,
            lut_entries: 256,
        }
    }
}

/// A recovered response for one channel: LUT codes and linear values (non-decreasing).
#[derive(Debug, Clone, PartialEq)]
pub struct ResponseCurve {
    /// Raw codes, evenly spaced over 0..=2^bit_depth - 1.
    pub codes: Vec<f64>,
    /// Linear value (DN above black) at each code.
    pub values: Vec<f64>,
    /// The solved log response at the nodes (before normalisation), for plots.
    pub node_codes: Vec<f64>,
    /// `g` at each node.
    pub node_g: Vec<f64>,
    /// Number of pixels used.
    pub pixels_used: usize,
}

/// Largest number of nodes: the dense K x K solve stays under a second.
const MAX_NODES: usize = 1024;
/// Candidate pixels considered per requested sample when choosing pixels (the choice spreads
/// the sampled pixels over the scene's brightness range).
const CANDIDATES_PER_SAMPLE: usize = 16;
/// The code axis is measured in units of 1/255 of the node range for the smoothness term, so
/// that lambda means what it means in Debevec & Malik's 8-bit formulation at any bit depth.
const SMOOTHNESS_CODE_UNITS: f64 = 255.0;

fn fit_err(detail: impl Into<String>) -> CalibrationError {
    CalibrationError::fit("recover_response", detail)
}

fn check_params(p: &ResponseParams) -> Result<u32, CalibrationError> {
    if !(8..=16).contains(&p.bit_depth) {
        return Err(fit_err(format!(
            "bit_depth {} is outside 8..=16",
            p.bit_depth
        )));
    }
    let max = (1u32 << p.bit_depth) - 1;
    if u32::from(p.white_level) > max || p.black_level >= p.white_level {
        return Err(fit_err(format!(
            "need black_level < white_level <= {max}, got {} and {}",
            p.black_level, p.white_level
        )));
    }
    let span = usize::from(p.white_level - p.black_level);
    if p.nodes < 4 || p.nodes > MAX_NODES.min(span + 1) {
        return Err(fit_err(format!(
            "nodes {} must be in 4..={} (and at most one per code value)",
            p.nodes,
            MAX_NODES.min(span + 1)
        )));
    }
    if !(p.lambda.is_finite() && p.lambda >= 0.0) {
        return Err(fit_err(format!(
            "lambda must be a finite number >= 0, got {}",
            p.lambda
        )));
    }
    if p.samples < 2 {
        return Err(fit_err(format!(
            "samples must be at least 2, got {}",
            p.samples
        )));
    }
    if p.lut_entries < 2 || p.lut_entries > max as usize + 1 {
        return Err(fit_err(format!(
            "lut_entries must be in 2..={}, got {}",
            max + 1,
            p.lut_entries
        )));
    }
    Ok(max)
}

/// Recovers one channel's response from a bracket: `images[j]` holds the same pixels (any
/// subset, in the same order in every image) taken with exposure time `exposures_s[j]`.
///
/// Objective: `(1/D) sum_ij [w(Z_ij) (g(Z_ij) - ln E_i - ln dt_j)]^2 + lambda (1/(K-2))
/// sum_k [w(z_k) g''(z_k)]^2`, with D the number of weighted observations, `w` the hat
/// function (0 at black and white, 1 in the middle), and `g''` the second difference over
/// nodes in units of 1/255 of the code range; `g` at the middle node is fixed to 0.
pub fn recover_response(
    images: &[&[u16]],
    exposures_s: &[f64],
    params: &ResponseParams,
) -> Result<ResponseCurve, CalibrationError> {
    let max_code = check_params(params)?;
    if images.len() < 2 || images.len() != exposures_s.len() {
        return Err(fit_err(format!(
            "need at least 2 images with one exposure time each, got {} images and {} times",
            images.len(),
            exposures_s.len()
        )));
    }
    if let Some(t) = exposures_s.iter().find(|t| !(t.is_finite() && **t > 0.0)) {
        return Err(fit_err(format!(
            "exposure times must be positive seconds, got {t}"
        )));
    }
    let (tmin, tmax) = exposures_s
        .iter()
        .fold((f64::MAX, f64::MIN), |(lo, hi), &t| (lo.min(t), hi.max(t)));
    if tmax / tmin < 1.0 + 1e-9 {
        return Err(fit_err(
            "all exposure times are equal; a bracket needs different times",
        ));
    }
    let n = images[0].len();
    if n == 0 || images.iter().any(|im| im.len() != n) {
        return Err(fit_err("images must be non-empty and all the same size"));
    }

    let black = f64::from(params.black_level);
    let white = f64::from(params.white_level);
    let k_nodes = params.nodes;
    let span = white - black;
    let hat = |z: f64| -> f64 { (1.0 - ((2.0 * (z - black) / span) - 1.0).abs()).max(0.0) };
    let ln_t: Vec<f64> = exposures_s.iter().map(|t| t.ln()).collect();

    let pixels = choose_pixels(images, params.samples, &hat);
    if pixels.is_empty() {
        return Err(fit_err(
            "no pixel is between black and white in any exposure",
        ));
    }

    // Normal equations reduced to g (Schur complement over the ln E_i).
    let mut a = vec![0.0; k_nodes * k_nodes];
    let mut b = vec![0.0; k_nodes];
    let rows: usize = pixels
        .iter()
        .map(|&i| {
            images
                .iter()
                .filter(|im| hat(f64::from(im[i])) > 0.0)
                .count()
        })
        .sum();
    let inv_d = 1.0 / rows as f64;
    let mut used = 0usize;
    // Sparse per-pixel coupling vector: (node, coefficient); at most 2 per exposure.
    let mut coupling: Vec<(usize, f64)> = Vec::with_capacity(2 * images.len());
    for &i in &pixels {
        coupling.clear();
        let (mut aee, mut be) = (0.0, 0.0);
        for (j, im) in images.iter().enumerate() {
            let z = f64::from(im[i]);
            let w = hat(z);
            if w <= 0.0 {
                continue;
            }
            let w2 = w * w * inv_d;
            let u = ((z - black) / span * (k_nodes - 1) as f64).clamp(0.0, (k_nodes - 1) as f64);
            let k = (u.floor() as usize).min(k_nodes - 2);
            let t = u - k as f64;
            let c = [(k, 1.0 - t), (k + 1, t)];
            for &(p, cp) in &c {
                for &(q, cq) in &c {
                    a[p * k_nodes + q] += w2 * cp * cq;
                }
                b[p] += w2 * cp * ln_t[j];
                coupling.push((p, -w2 * cp));
            }
            aee += w2;
            be -= w2 * ln_t[j];
        }
        if aee <= 0.0 {
            continue;
        }
        used += 1;
        for &(p, cp) in &coupling {
            for &(q, cq) in &coupling {
                a[p * k_nodes + q] -= cp * cq / aee;
            }
            b[p] -= cp * be / aee;
        }
    }

    // Smoothness: lambda/(K-2) * sum_k (w_k (g_{k-1} - 2 g_k + g_{k+1}) / h^2)^2.
    let h = SMOOTHNESS_CODE_UNITS / (k_nodes - 1) as f64;
    let smooth = params.lambda / (k_nodes - 2) as f64;
    for k in 1..k_nodes - 1 {
        let zk = black + span * k as f64 / (k_nodes - 1) as f64;
        let wk = hat(zk) / (h * h);
        let coef = [(k - 1, wk), (k, -2.0 * wk), (k + 1, wk)];
        for &(p, cp) in &coef {
            for &(q, cq) in &coef {
                a[p * k_nodes + q] += smooth * cp * cq;
            }
        }
    }

    // Fix g at the middle node to 0 (the curve is defined up to a constant).
    let mid = k_nodes / 2;
    for q in 0..k_nodes {
        a[mid * k_nodes + q] = 0.0;
        a[q * k_nodes + mid] = 0.0;
    }
    a[mid * k_nodes + mid] = 1.0;
    b[mid] = 0.0;
    solve_dense(k_nodes, &mut a, &mut b).map_err(|_| {
        fit_err(
            "the bracket does not constrain the response (too few distinct pixel values or \
             exposures; try more samples, more exposures or a larger lambda)",
        )
    })?;
    let mut g = b;
    if g.iter().any(|v| !v.is_finite()) {
        return Err(fit_err("the solve produced non-finite values"));
    }
    // Monotonic: a response never decreases (noise can make g dip where data are sparse).
    for k in 1..k_nodes {
        if g[k] < g[k - 1] {
            g[k] = g[k - 1];
        }
    }
    let node_codes: Vec<f64> = (0..k_nodes)
        .map(|k| black + span * k as f64 / (k_nodes - 1) as f64)
        .collect();
    let g_at = |z: f64| -> f64 {
        let u = ((z - black) / span * (k_nodes - 1) as f64).clamp(0.0, (k_nodes - 1) as f64);
        let k = (u.floor() as usize).min(k_nodes - 2);
        let t = u - k as f64;
        g[k] * (1.0 - t) + g[k + 1] * t
    };
    let z_ref = 0.5 * (black + white);
    let norm = (z_ref - black) / g_at(z_ref).exp();
    let codes: Vec<f64> = (0..params.lut_entries)
        .map(|e| (max_code as f64 * e as f64 / (params.lut_entries - 1) as f64).round())
        .collect();
    let values: Vec<f64> = codes
        .iter()
        .map(|&z| {
            if z <= black {
                0.0
            } else {
                norm * g_at(z.min(white)).exp()
            }
        })
        .collect();
    Ok(ResponseCurve {
        codes,
        values,
        node_codes,
        node_g: g,
        pixels_used: used,
    })
}

/// Chooses up to `samples` pixel indices spread over the scene's brightness range: candidates
/// on a regular stride, binned by the sum of their codes over the bracket (monotonic in
/// irradiance), one per bin first, then the rest in order. Pixels with no weighted
/// observation are skipped.
fn choose_pixels(images: &[&[u16]], samples: usize, hat: &dyn Fn(f64) -> f64) -> Vec<usize> {
    let n = images[0].len();
    let stride = (n / (samples * CANDIDATES_PER_SAMPLE)).max(1);
    let candidates: Vec<(usize, u64)> = (0..n)
        .step_by(stride)
        .filter(|&i| images.iter().any(|im| hat(f64::from(im[i])) > 0.0))
        .map(|i| (i, images.iter().map(|im| u64::from(im[i])).sum()))
        .collect();
    if candidates.len() <= samples {
        return candidates.into_iter().map(|(i, _)| i).collect();
    }
    let lo = candidates.iter().map(|c| c.1).min().unwrap_or(0);
    let hi = candidates.iter().map(|c| c.1).max().unwrap_or(0);
    let range = (hi - lo).max(1) as f64;
    let mut taken = vec![false; samples];
    let mut chosen = Vec::with_capacity(samples);
    let mut rest = Vec::new();
    for &(i, s) in &candidates {
        let bin = (((s - lo) as f64 / range) * (samples - 1) as f64) as usize;
        if !taken[bin] {
            taken[bin] = true;
            chosen.push(i);
        } else {
            rest.push(i);
        }
    }
    let missing = samples - chosen.len();
    let step = (rest.len() / missing.max(1)).max(1);
    chosen.extend(rest.into_iter().step_by(step).take(missing));
    chosen
}

/// Recovers a response per channel class (R, G, B, P) from a bracket of raw mosaics: each
/// frame is `width` pixels wide with the CFA `tile`; the sites of each channel form that
/// channel's images. The LUTs share their codes.
pub fn recover_response_mosaic(
    frames: &[&[u16]],
    width: usize,
    tile: &CfaTile,
    exposures_s: &[f64],
    params: &ResponseParams,
) -> Result<ResponseLut, CalibrationError> {
    if width == 0
        || frames.is_empty()
        || frames
            .iter()
            .any(|f| f.len() != frames[0].len() || f.len() % width != 0)
    {
        return Err(fit_err(
            "frames must be non-empty, all the same size, a whole number of rows of width",
        ));
    }
    let mut codes = Vec::new();
    let mut values: [Vec<f64>; 4] = Default::default();
    for ch in Channel::ALL {
        let per_frame: Vec<Vec<u16>> = frames
            .iter()
            .map(|f| {
                f.iter()
                    .enumerate()
                    .filter(|(i, _)| tile.channel_at(i % width, i / width) == ch)
                    .map(|(_, &v)| v)
                    .collect()
            })
            .collect();
        let refs: Vec<&[u16]> = per_frame.iter().map(Vec::as_slice).collect();
        let curve = recover_response(&refs, exposures_s, params).map_err(|e| match e {
            CalibrationError::Fit { what, detail } => CalibrationError::Fit {
                what,
                detail: format!("channel {}: {detail}", ch.letter()),
            },
            other => other,
        })?;
        codes = curve.codes;
        values[ch.index()] = curve.values;
    }
    Ok(ResponseLut { codes, values })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// SplitMix64: a small deterministic generator for synthetic scenes.
    struct Rng(u64);
    impl Rng {
        fn next_u64(&mut self) -> u64 {
            self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^ (z >> 31)
        }
        fn uniform(&mut self) -> f64 {
            (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
        }
        fn normal(&mut self) -> f64 {
            let (u1, u2) = (self.uniform().max(1e-300), self.uniform());
            (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
        }
    }

    /// A bracket of `n` pixels with log-uniform irradiance over 4 decades, 8 exposures a stop
    /// apart, through `response` (exposure in 0..1 -> code), plus Gaussian noise, quantised.
    fn bracket(
        n: usize,
        response: &dyn Fn(f64) -> f64,
        max: f64,
        noise_dn: f64,
        seed: u64,
    ) -> (Vec<Vec<u16>>, Vec<f64>) {
        let mut rng = Rng(seed);
        let e: Vec<f64> = (0..n)
            .map(|_| 10f64.powf(-2.0 + 4.0 * rng.uniform()))
            .collect();
        let times: Vec<f64> = (0..8).map(|k| (1.0 / 128.0) * 2f64.powi(k)).collect();
        let images = times
            .iter()
            .map(|&t| {
                e.iter()
                    .map(|&ei| {
                        let z = response((ei * t).min(1.0)) + noise_dn * rng.normal();
                        z.round().clamp(0.0, max) as u16
                    })
                    .collect()
            })
            .collect();
        (images, times)
    }

    /// Gamma 1/2.2 with a toe: `code = black + span * ((x + toe)^(1/2.2) - toe^(1/2.2)) / norm`.
    const TOE: f64 = 0.01;
    fn gamma_toe(x: f64) -> f64 {
        let g = 1.0 / 2.2;
        ((x + TOE).powf(g) - TOE.powf(g)) / ((1.0 + TOE).powf(g) - TOE.powf(g))
    }
    fn gamma_toe_inverse(y: f64) -> f64 {
        let g = 1.0 / 2.2;
        (y * ((1.0 + TOE).powf(g) - TOE.powf(g)) + TOE.powf(g)).powf(2.2) - TOE
    }

    /// Largest relative error of `curve` against the true inverse over codes whose hat weight
    /// is at least 0.2 (the well-exposed range), after matching scale at the middle code.
    fn max_rel_error(curve: &ResponseCurve, p: &ResponseParams, truth: &dyn Fn(f64) -> f64) -> f64 {
        let (black, white) = (f64::from(p.black_level), f64::from(p.white_level));
        let mid = 0.5 * (black + white);
        let scale = (mid - black) / truth(mid);
        let lut = ResponseLut {
            codes: curve.codes.clone(),
            values: [curve.values.clone(), vec![], vec![], vec![]],
        };
        let mut worst: f64 = 0.0;
        let mut z = black;
        while z <= white {
            let w = 1.0 - (2.0 * (z - black) / (white - black) - 1.0).abs();
            if w >= 0.2 {
                let want = scale * truth(z);
                worst = worst.max((lut.eval(0, z) / want - 1.0).abs());
            }
            z += 1.0;
        }
        worst
    }

    #[test]
    fn recovers_gamma_with_toe_within_2_percent() {
        for bits in [8u32, 12] {
            let p = ResponseParams::new(bits);
            let max = f64::from(p.white_level);
            let (images, times) =
                bracket(20_000, &|x| max * gamma_toe(x), max, 0.5, 7 + bits as u64);
            let refs: Vec<&[u16]> = images.iter().map(Vec::as_slice).collect();
            let curve = recover_response(&refs, &times, &p).unwrap();
            let err = max_rel_error(&curve, &p, &|z| gamma_toe_inverse(z / max));
            println!("{bits}-bit gamma-with-toe: max relative error {err:.4} over the well-exposed range ({} pixels)", curve.pixels_used);
            assert!(err < 0.02, "{bits} bit: {err}");
            assert!(
                curve.values.windows(2).all(|w| w[1] >= w[0]),
                "not monotonic"
            );
        }
    }

    #[test]
    fn linear_sensor_gives_a_linear_lut() {
        let mut p = ResponseParams::new(12);
        p.black_level = 64;
        let (black, max) = (64.0, 4095.0);
        let (images, times) = bracket(20_000, &|x| black + (max - black) * x, max, 2.0, 99);
        let refs: Vec<&[u16]> = images.iter().map(Vec::as_slice).collect();
        let curve = recover_response(&refs, &times, &p).unwrap();
        let err = max_rel_error(&curve, &p, &|z| z - black);
        println!("12-bit linear: max relative error {err:.4} vs Z - black");
        assert!(err < 0.01, "{err}");
        // At and below black the LUT is 0, as for response = "linear".
        assert_eq!(curve.values[0], 0.0);
    }

    #[test]
    fn mosaic_recovery_gives_one_lut_per_channel() {
        // A 64 x 64 mosaic where every site is an independent pixel of a linear sensor; the
        // four channels must each come out linear.
        let p = ResponseParams::new(10);
        let (images, times) = bracket(64 * 64, &|x| 1023.0 * x, 1023.0, 0.5, 5);
        let refs: Vec<&[u16]> = images.iter().map(Vec::as_slice).collect();
        let lut = recover_response_mosaic(&refs, 64, &CfaTile::default(), &times, &p).unwrap();
        for c in 0..4 {
            let v = lut.eval(c, 700.0);
            assert!((v / 700.0 - 1.0).abs() < 0.03, "channel {c}: {v}");
        }
        assert!(recover_response_mosaic(&refs, 63, &CfaTile::default(), &times, &p).is_err());
    }

    #[test]
    fn bad_brackets_are_errors() {
        let p = ResponseParams::new(8);
        let a = vec![10u16, 20, 30];
        let b = vec![20u16, 40, 60];
        let e = recover_response(&[&a, &b], &[0.01], &p)
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("recover_response: need at least 2 images"),
            "{e}"
        );
        let e = recover_response(&[&a, &b], &[0.01, 0.01], &p)
            .unwrap_err()
            .to_string();
        assert!(e.contains("all exposure times are equal"), "{e}");
        let e = recover_response(&[&a, &b], &[0.01, -1.0], &p)
            .unwrap_err()
            .to_string();
        assert!(e.contains("positive seconds"), "{e}");
        let sat = vec![255u16; 3];
        let e = recover_response(&[&sat, &sat], &[0.01, 0.02], &p)
            .unwrap_err()
            .to_string();
        assert!(e.contains("no pixel"), "{e}");
        let mut q = p.clone();
        q.nodes = 2;
        assert!(recover_response(&[&a, &b], &[0.01, 0.02], &q).is_err());
        let mut q = p.clone();
        q.bit_depth = 20;
        assert!(recover_response(&[&a, &b], &[0.01, 0.02], &q).is_err());
    }
}
