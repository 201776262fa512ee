//! Durand & Dorsey 2002 ("Fast bilateral filtering for the display of high-dynamic-range
//! images") on log10 luminance, the default `hdrToLdr` (model.md section 8):
//!
//! ```text
//! base   = bilateral(log10 L)     spatial sigma 2% of the image size, range sigma 0.4 log10
//! detail = log10 L - base
//! out    = c (base - max_base) + detail,   c = log10(5) / (max_base - min_base)
//! ```
//!
//! so the base layer spans a contrast of 5:1 (its maximum at display white) and detail is
//! kept. Units are log10 throughout (pfstmo_durand02 and OpenCV use natural logs for the same
//! names). `c` is capped at `max_compression` (1: a low-contrast scene is not expanded).
//!
//! Fast bilateral: a bilateral grid (Chen, Paris & Durand 2007). Every `splat_step`-th pixel
//! of every `splat_step`-th row is added to the nearest cell of a grid with one cell per
//! spatial sigma and per range sigma; the grid (value sum and count) is blurred with the
//! binomial [1 4 6 4 1] / 16 along each axis (a Gaussian of one cell); each pixel's base is the
//! trilinear interpolation of value sum over count at its position. Its error against the
//! brute-force bilateral ([`bilateral_reference`]) is measured in this module's tests.
//!
//! Reduced resolution, twice: the grid has one cell per spatial sigma (26 px at 1320x736) and
//! per 0.4 decade, and it is splatted from every `step`-th pixel of every `step`-th row (the
//! renderer hands [`ToneMap::analyse`] only the samples it asks for with
//! [`ToneMap::sample_step`]). The step follows the grid: at least [`SAMPLES_PER_SIGMA`]
//! samples per spatial sigma, and never below 2 (with the default sigma: 2 below 960 px of the
//! larger side, 3 below 1280, 4 below 1600, so 4 at 1320x736: a sixteenth of the pixels).
//! Both errors are measured in `grid_bilateral_is_close_to_the_brute_force_one` (320x240) and
//! `grid_bilateral_at_the_benchmark_size_is_close_to_the_brute_force_one`.
//!
//! Slicing per row ([`ToneMap::gains_row`]): the grid is first interpolated to the row (one
//! x-z slice, linear in y), then each pixel interpolates the four (sum, count) pairs around
//! it in x and z (with AVX2: 16-byte loads of each pixel's two (sum, count) pairs, the lerps
//! on the loaded quads and a partial transpose, `slice_lerp8`; the gain's exp2 in the same
//! loop; with AVX-512 the same operations 16 pixels at a time on pairs fetched by gathers,
//! `render/durand_avx512.rs`, the same bits). [`Durand::base_row`] (trilinear in the grid
//! itself) is the per-pixel reference, and what `Isa::Scalar` runs. The grid's blur and the splat's cell indices run the best ISA of
//! the CPU whatever the renderer's `Isa` (they give the same bits on every ISA, and
//! [`ToneInput`] carries none).
//!
//! "Image size" is the larger side (1320 x 736: sigma 26.4 px). `min_base` and `max_base` are
//! the 0.5% and 99.5% points of the base values of the grid's cells weighted by the samples
//! each cell holds (a robust stand-in for Durand & Dorsey's plain minimum and maximum, which
//! noise moves from frame to frame), and go through [`Anchor`]s, the temporally stable
//! normalisation.
//!
//! Pixels whose `log_lum` is not finite (black, saturated) take no part and get gain 0.

use crate::error::PipelineError;
use crate::radiance::bands;

use super::fastmath;
use super::simd::{multiversion, multiversion_ops};
use super::tonemap::{check_tau, Anchor, ToneInput, ToneMap, DEFAULT_TAU_S};
use crate::isa::Isa;

/// Cells of padding around the grid on every axis: the 5-tap blur reaches two cells.
pub(super) const PAD: usize = 2;
/// Most range cells (before padding). Why 64: 64 x 0.4 = 25.6 decades, more than any scene
/// and sensor hold (values beyond fall into the end cells); it bounds the grid made in `new`.
const MAX_RANGE_CELLS: usize = 64;
/// Bins of the histogram of base values that `min_base`/`max_base` are read from, and their
/// width (log10). Why 0.01 decade: 0.2% of the 5:1 output range per bin, far below a display
/// code; 4096 bins span 41 decades, more than the grid's 64 range cells of 0.4 (plus padding).
const BASE_BINS: usize = 4096;
const BASE_BIN_LOG10: f32 = 0.01;
/// The fraction of the pixels whose base may lie beyond `min_base` / `max_base` at each end.
/// Why 0.5%: Durand & Dorsey take the plain minimum and maximum, which a handful of noisy or
/// specular pixels can move from frame to frame (flicker); a 0.5% tail is too small to matter
/// for the picture (those pixels keep their detail and clip at white or black) and makes the
/// range a robust, count-weighted statistic.
const BASE_TAIL: f32 = 0.005;
/// Below this interpolated count the base is the pixel's own value (no neighbours in range).
pub(super) const MIN_WEIGHT: f32 = 1e-6;
/// Samples per spatial sigma (per axis) that the automatic splat step keeps. Why 6.4: at
/// 1320x736 (sigma 26.4 px, step 4) the grid's error against the brute force grows from mean
/// 0.0050 / p99 0.0188 log10 at step 2 to 0.0053 / 0.0211, and the change of the base between
/// two draws of +-0.1 decade pixel noise from 0.0032 to 0.0040 mean; at step 8 (3.3 samples
/// per sigma) the error is 0.0065 / 0.0281 and the noise change 0.0064
/// (`grid_bilateral_at_the_benchmark_size_is_close_to_the_brute_force_one`).
pub const SAMPLES_PER_SIGMA: f64 = 6.4;
/// The smallest automatic splat step. Why 2: the fixed step before the automatic one, whose
/// error at 3.2 samples per sigma (320x240) `grid_bilateral_is_close_to_the_brute_force_one`
/// bounds; a finer step would make small frames slower than they were.
const MIN_AUTO_SPLAT_STEP: usize = 2;
/// The largest splat step. Why 16: a bound on the sample buffers' shapes; a step beyond the
/// grid's cell would leave cells without samples.
const MAX_SPLAT_STEP: usize = 16;

/// Settings of [`Durand`] (Durand & Dorsey 2002's parameters, in log10 units).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DurandParams {
    /// Spatial sigma as a fraction of the larger image side (0.02).
    pub sigma_spatial_frac: f64,
    /// Spatial sigma in pixels; overrides the fraction when set (tests, small images).
    pub sigma_spatial_px: Option<f64>,
    /// Range sigma, log10 units (0.4).
    pub sigma_range: f64,
    /// Contrast of the compressed base layer, log10 (log10 5).
    pub target_contrast_log10: f64,
    /// Largest compression factor (1: never expand contrast).
    pub max_compression: f64,
    /// Splat every n-th pixel of every n-th row; `None` (the default): the largest step that
    /// leaves [`SAMPLES_PER_SIGMA`] samples per spatial sigma, at least 2 (see the module
    /// docs; the grid's cells are tens of pixels wide, so the subsampling moves the base by
    /// well under 0.01 log10).
    pub splat_step: Option<usize>,
    /// Time constant of the base-range anchors, s.
    pub tau_s: f64,
}

impl Default for DurandParams {
    fn default() -> Self {
        DurandParams {
            sigma_spatial_frac: 0.02,
            sigma_spatial_px: None,
            sigma_range: 0.4,
            target_contrast_log10: 5f64.log10(),
            max_compression: 1.0,
            splat_step: None,
            tau_s: DEFAULT_TAU_S,
        }
    }
}

impl DurandParams {
    pub fn validate(&self) -> Result<(), PipelineError> {
        let pos = |field: &'static str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(PipelineError::value(field, format!("{v}; expected > 0")))
            }
        };
        pos("durand.sigma_spatial_frac", self.sigma_spatial_frac)?;
        if let Some(px) = self.sigma_spatial_px {
            pos("durand.sigma_spatial_px", px)?;
        }
        pos("durand.sigma_range", self.sigma_range)?;
        pos("durand.target_contrast_log10", self.target_contrast_log10)?;
        pos("durand.max_compression", self.max_compression)?;
        if let Some(step) = self.splat_step {
            if !(1..=MAX_SPLAT_STEP).contains(&step) {
                return Err(PipelineError::value(
                    "durand.splat_step",
                    format!("{step}; expected 1 to {MAX_SPLAT_STEP}"),
                ));
            }
        }
        check_tau(self.tau_s)
    }
}

/// One thread's splat: its grid, its rows and its row of cell indices.
struct SplatJob<'a> {
    grid: &'a mut [f32],
    idx: &'a mut [u32],
    rows: std::ops::Range<usize>,
}

/// Durand & Dorsey 2002 with a bilateral grid. Buffers are made in [`Durand::new`].
#[derive(Debug)]
pub struct Durand {
    params: DurandParams,
    /// The splat step (`params.splat_step` or the automatic one).
    step: usize,
    width: usize,
    height: usize,
    threads: usize,
    /// Spatial cell size, px, and its inverse.
    sigma_s: f32,
    inv_sigma_s: f32,
    inv_sigma_r: f32,
    gx: usize,
    gy: usize,
    /// Range cells of this frame including padding (the z stride).
    gz: usize,
    /// log10 luminance at range cell `PAD`.
    lo: f32,
    /// Per-thread splat grids (pairs value, count), then the summed raw grid and two blur
    /// buffers.
    splats: Vec<Vec<f32>>,
    /// Per thread: one sample row's grid index (value slot) per sample, `trash` where the
    /// sample takes no part.
    splat_idx: Vec<Vec<u32>>,
    /// The nearest spatial cell of every sample column (every `splat_step`-th column), and
    /// its offset in the grid (`2 gz` floats per cell) for this frame's `gz`.
    col_near_samp: Vec<u32>,
    col_off_samp: Vec<u32>,
    /// The slot (value, count) past the grid where the splat adds the samples that take no
    /// part (cleared every frame), so its run loop needs no test for them.
    trash: usize,
    raw: Vec<f32>,
    blur_a: Vec<f32>,
    blur_b: Vec<f32>,
    /// Nearest spatial cell of every row (splat), and the lower cell and weight of every
    /// column (slice).
    row_near: Vec<u32>,
    col_lo: Vec<u32>,
    col_w: Vec<f32>,
    /// The largest `col_lo` (the slice's bound check).
    col_lo_max: usize,
    /// `col_lo` times this frame's `2 gz`: each column's offset in the row slice.
    col_off: Vec<u32>,
    /// Histogram of cell base values (count-weighted), for the base range.
    base_hist: Vec<f32>,
    max_anchor: Anchor,
    min_anchor: Anchor,
    /// This frame's `c` and `c * max_base`.
    compression: f32,
    offset: f32,
    empty: bool,
}

impl Durand {
    /// A Durand operator for `width x height` frames with row bands for `threads`.
    pub fn new(
        width: usize,
        height: usize,
        threads: usize,
        params: DurandParams,
    ) -> Result<Durand, PipelineError> {
        params.validate()?;
        bands::check_threads(threads)?;
        if width == 0 || height == 0 {
            return Err(PipelineError::geometry("durand.size", "the frame is empty"));
        }
        let sigma_s = params
            .sigma_spatial_px
            .unwrap_or(params.sigma_spatial_frac * width.max(height) as f64)
            .max(1.0) as f32;
        let step = params.splat_step.unwrap_or_else(|| {
            ((f64::from(sigma_s) / SAMPLES_PER_SIGMA) as usize)
                .clamp(MIN_AUTO_SPLAT_STEP, MAX_SPLAT_STEP)
        });
        let inv = 1.0 / sigma_s;
        let cells = |n: usize| ((n - 1) as f32 * inv).ceil() as usize + 1 + 2 * PAD;
        let (gx, gy) = (cells(width), cells(height));
        let gz_max = MAX_RANGE_CELLS + 2 * PAD;
        let size = gx * gy * gz_max * 2;
        let near = |i: usize| ((i as f32 * inv).round() as usize + PAD) as u32;
        let col_lo: Vec<u32> = (0..width)
            .map(|x| (x as f32 * inv).floor() as u32 + PAD as u32)
            .collect();
        Ok(Durand {
            params,
            step,
            width,
            height,
            threads,
            sigma_s,
            inv_sigma_s: inv,
            inv_sigma_r: (1.0 / params.sigma_range) as f32,
            gx,
            gy,
            gz: 1 + 2 * PAD,
            lo: 0.0,
            splats: (0..threads).map(|_| vec![0.0; size + 2]).collect(),
            splat_idx: (0..threads)
                .map(|_| vec![0; width.div_ceil(step)])
                .collect(),
            col_near_samp: (0..width).step_by(step).map(near).collect(),
            col_off_samp: vec![0; width.div_ceil(step)],
            trash: size,
            raw: vec![0.0; size],
            blur_a: vec![0.0; size],
            blur_b: vec![0.0; size],
            row_near: (0..height).map(near).collect(),
            col_lo_max: col_lo.iter().copied().max().unwrap_or(0) as usize,
            col_off: vec![0; width],
            col_lo,
            col_w: (0..width)
                .map(|x| {
                    let f = x as f32 * inv;
                    f - f.floor()
                })
                .collect(),
            base_hist: vec![0.0; BASE_BINS],
            max_anchor: Anchor::new(params.tau_s),
            min_anchor: Anchor::new(params.tau_s),
            compression: 1.0,
            offset: 0.0,
            empty: true,
        })
    }

    /// The spatial sigma in pixels.
    pub fn sigma_spatial_px(&self) -> f32 {
        self.sigma_s
    }

    /// The smoothed `(min_base, max_base)` in log10 units, once a frame has been analysed.
    pub fn base_range(&self) -> Option<(f64, f64)> {
        Some((self.min_anchor.value()?, self.max_anchor.value()?))
    }

    /// Writes the base layer (bilateral-filtered log10 luminance) of row `y`; pixels whose
    /// `log_lum` is not finite get `-inf`.
    pub fn base_row(&self, y: usize, log_lum: &[f32], out: &mut [f32]) {
        let fy = y as f32 * self.inv_sigma_s;
        let y0 = fy.floor() as usize + PAD;
        let wy = fy - fy.floor();
        let zmax = (self.gz - 1) as f32 - 1e-3;
        let g = &self.blur_a;
        let row0 = y0 * self.gx * self.gz * 2;
        let row1 = (y0 + 1) * self.gx * self.gz * 2;
        let gz2 = self.gz * 2;
        for (x, (o, &v)) in out.iter_mut().zip(log_lum).enumerate() {
            if !v.is_finite() || self.empty {
                *o = f32::NEG_INFINITY;
                continue;
            }
            let x0 = self.col_lo[x] as usize;
            let wx = self.col_w[x];
            let fz = ((v - self.lo) * self.inv_sigma_r + PAD as f32).clamp(0.0, zmax);
            let z0 = fz as usize;
            let wz = fz - z0 as f32;
            let mut num = 0.0f32;
            let mut den = 0.0f32;
            for (row, wyy) in [(row0, 1.0 - wy), (row1, wy)] {
                for (xi, wxx) in [(x0, 1.0 - wx), (x0 + 1, wx)] {
                    let i = row + xi * gz2 + z0 * 2;
                    let w_xy = wyy * wxx;
                    let (a0, b0, a1, b1) = (g[i], g[i + 1], g[i + 2], g[i + 3]);
                    num += w_xy * ((1.0 - wz) * a0 + wz * a1);
                    den += w_xy * ((1.0 - wz) * b0 + wz * b1);
                }
            }
            *o = if den > MIN_WEIGHT { num / den } else { v };
        }
    }

    /// Length of the per-band scratch of [`ToneMap::gains_row`]: one row slice of the grid.
    fn slice_len(&self) -> usize {
        self.gx * (MAX_RANGE_CELLS + 2 * PAD) * 2
    }

    /// The grid interpolated to row `y` (linear in y between its two grid rows): an x-z slice
    /// of `gx * gz` (value sum, count) pairs, so that each pixel then needs only the four
    /// pairs around it.
    fn slice_row(&self, isa: Isa, y: usize, out: &mut [f32]) {
        let fy = y as f32 * self.inv_sigma_s;
        let y0 = fy.floor() as usize + PAD;
        let wy = fy - fy.floor();
        let n = self.gx * self.gz * 2;
        let g = &self.blur_a;
        let (a, b) = (&g[y0 * n..(y0 + 1) * n], &g[(y0 + 1) * n..(y0 + 2) * n]);
        lerp_rows(isa, wy, a, b, &mut out[..n]);
    }

    /// Sums the per-thread grids into `raw` and blurs it into `blur_a`.
    fn reduce_and_blur(&mut self) {
        let n = self.gx * self.gy * self.gz * 2;
        let (raw, splats) = (&mut self.raw[..n], &mut self.splats);
        raw.fill(0.0);
        let trash = self.trash;
        for s in splats.iter_mut() {
            for (r, v) in raw.iter_mut().zip(&mut s[..n]) {
                *r += *v;
                *v = 0.0;
            }
            s[trash..trash + 2].fill(0.0);
        }
        let (gx, gy, gz) = (self.gx, self.gy, self.gz);
        // z, then x, then y: raw -> a -> b -> a. Every ISA gives the same bits (plain
        // multiplies and adds in the same order), so this takes the best one, as the splat.
        let isa = Isa::detect();
        blur_axis(isa, &self.raw[..n], &mut self.blur_a[..n], gy * gx, gz, 1);
        blur_axis(isa, &self.blur_a[..n], &mut self.blur_b[..n], gy, gx, gz);
        blur_axis(
            isa,
            &self.blur_b[..n],
            &mut self.blur_a[..n],
            1,
            gy,
            gx * gz,
        );
    }
}

multiversion! {
    /// [1 4 6 4 1] / 16 along one grid axis. The grid is `outer` independent blocks; each
    /// block is a line of `len` elements along the axis, and each element is `inner`
    /// consecutive (value, count) pairs (1 for the z axis, a whole z column for x, a whole x-z
    /// plane for y). Taps outside the grid count as 0 (the padding cells are empty anyway).
    ///
    /// Written as five shifted multiply-adds over each whole block (the shift of tap `t` is
    /// `(t - 2) * inner` pairs), so every loop is a plain contiguous one that vectorises.
    fn blur_axis(src: &[f32], dst: &mut [f32], outer: usize, len: usize, inner: usize) {
        blur_axis_body(src, dst, outer, len, inner)
    }
}

/// The body of [`blur_axis`].
#[inline(always)]
fn blur_axis_body(src: &[f32], dst: &mut [f32], outer: usize, len: usize, inner: usize) {
    // The binomial approximation of a Gaussian of sigma 1 cell (Chen et al. 2007).
    const K: [f32; 5] = [1.0 / 16.0, 4.0 / 16.0, 6.0 / 16.0, 4.0 / 16.0, 1.0 / 16.0];
    let run = inner * 2;
    let line = len * run;
    for (s, d) in src
        .chunks_exact(line)
        .zip(dst.chunks_exact_mut(line))
        .take(outer)
    {
        // The centre tap first (it covers the whole block), then the four shifted ones.
        for (o, &v) in d.iter_mut().zip(s) {
            *o = K[2] * v;
        }
        for (t, &kw) in K.iter().enumerate() {
            if t == 2 {
                continue;
            }
            let shift = (t.abs_diff(2)) * run;
            if shift >= line {
                continue;
            }
            if t > 2 {
                // d[j] += kw * s[j + shift]
                for (o, &v) in d[..line - shift].iter_mut().zip(&s[shift..]) {
                    *o += kw * v;
                }
            } else {
                // d[j] += kw * s[j - shift]
                for (o, &v) in d[shift..].iter_mut().zip(&s[..line - shift]) {
                    *o += kw * v;
                }
            }
        }
    }
}

multiversion_ops! {
    /// `out = a + w (b - a)` (one multiply-add a lane where the ISA has them).
    fn lerp_rows<O>(w: f32, a: &[f32], b: &[f32], out: &mut [f32]) {
        for ((o, &a), &b) in out.iter_mut().zip(a).zip(b) {
            *o = O::madd(w, b - a, a);
        }
    }
}

/// Per-frame constants of [`slice_gains`].
pub(super) struct SliceK {
    /// Floats per x column of the slice (`2 gz`).
    pub(super) gz2: usize,
    pub(super) lo: f32,
    pub(super) inv_r: f32,
    pub(super) zmax: f32,
}

/// Checks the one bound every index of [`slice_gains`] relies on: `(x0 + 2) * 2 gz <=
/// slice.len()` for every column's `x0`, all at most `max_x0` (true by construction in
/// `Durand::new`; checked once per row so that the lane loops carry no bounds checks).
fn slice_fits(k: &SliceK, slice: &[f32], max_x0: usize) -> bool {
    (max_x0 + 2) * k.gz2 <= slice.len() && k.zmax < (k.gz2 / 2) as f32 - 1.0
}

/// The base of one pixel from the row slice: the bilinear (x, z) interpolation of the
/// slice's (value sum, count) pairs, sum / count (the pixel's own value where the count is
/// below [`MIN_WEIGHT`]). The same numbers as [`Durand::base_row`] up to f32 rounding (y is
/// interpolated first here). Non-finite `v` gives a garbage base (the gain masks it).
#[inline(always)]
fn slice_pixel(k: &SliceK, slice: &[f32], x0: u32, wx: f32, v: f32) -> f32 {
    let vv = if v.is_finite() { v } else { k.lo };
    let fz = (vv - k.lo) * k.inv_r + PAD as f32;
    let fz = if fz > 0.0 { fz } else { 0.0 };
    let fz = if fz < k.zmax { fz } else { k.zmax };
    let z0 = fz as u32;
    let wz = fz - z0 as f32;
    let i = (x0 as usize)
        .wrapping_mul(k.gz2)
        .wrapping_add(2 * z0 as usize);
    let j = i.wrapping_add(k.gz2);
    // In bounds by `slice_fits` (x0 + 1 < gx and z0 + 1 < gz).
    let (a0, b0, a1, b1) = (slice[i], slice[i + 1], slice[i + 2], slice[i + 3]);
    let (c0, d0, c1, d1) = (slice[j], slice[j + 1], slice[j + 2], slice[j + 3]);
    let num = (1.0 - wx) * ((1.0 - wz) * a0 + wz * a1) + wx * ((1.0 - wz) * c0 + wz * c1);
    let den = (1.0 - wx) * ((1.0 - wz) * b0 + wz * b1) + wx * ((1.0 - wz) * d0 + wz * d1);
    if den > MIN_WEIGHT {
        num / den
    } else {
        v
    }
}

/// [`slice_pixel`] on a row (any instruction set).
fn slice_base_generic(
    k: &SliceK,
    slice: &[f32],
    col_lo: &[u32],
    col_w: &[f32],
    log: &[f32],
    out: &mut [f32],
) {
    for (((o, &v), &x0), &wx) in out.iter_mut().zip(log).zip(col_lo).zip(col_w) {
        *o = slice_pixel(k, slice, x0, wx, v);
    }
}

/// The interpolated (value sum, count) of eight pixels `k` from the row slice at `p`: each
/// pixel's four consecutive values `(a0, b0, a1, b1)` (z0 and z0 + 1) at `p + idx[k]` (column
/// x0) and `(c0, d0, c1, d1)` one column on, by 16-byte loads (pixel k in the low 128-bit
/// lane, k + 4 in the high one: cheaper than gathers, which cost about five cycles each).
/// The x lerp runs on the loaded quads as they are (`wx` broadcast in each lane by one
/// in-lane permute per pair of pixels), then one unpack stage pairs the z0 and z0 + 1 values
/// for the z lerp, and one shuffle stage gives the sums and counts: 40 instructions where
/// a full transpose before the lerps takes 44.
///
/// # Safety
/// The CPU must have AVX2 and FMA; every `idx[k] + gz2 + 4` must be within the slice at `p`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn slice_lerp8(
    p: *const f32,
    idx: &[u32; 8],
    gz2: usize,
    wx: std::arch::x86_64::__m256,
    wz: std::arch::x86_64::__m256,
) -> (std::arch::x86_64::__m256, std::arch::x86_64::__m256) {
    use std::arch::x86_64::*;
    // SAFETY: the caller's bounds.
    unsafe {
        let ld = |k: usize, off: usize| {
            let lo = _mm_loadu_ps(p.add(idx[k] as usize + off));
            _mm256_insertf128_ps::<1>(
                _mm256_castps128_ps256(lo),
                _mm_loadu_ps(p.add(idx[k + 4] as usize + off)),
            )
        };
        let lerp = |w: __m256, a: __m256, b: __m256| _mm256_fmadd_ps(w, _mm256_sub_ps(b, a), a);
        // r[k] = (A0, B0, A1, B1) of pixels k | k + 4, lerped in x.
        let r0 = lerp(_mm256_permute_ps::<0x00>(wx), ld(0, 0), ld(0, gz2));
        let r1 = lerp(_mm256_permute_ps::<0x55>(wx), ld(1, 0), ld(1, gz2));
        let r2 = lerp(_mm256_permute_ps::<0xaa>(wx), ld(2, 0), ld(2, gz2));
        let r3 = lerp(_mm256_permute_ps::<0xff>(wx), ld(3, 0), ld(3, gz2));
        // (A0 of k, k + 1, B0 of k, k + 1) and the same at z0 + 1, for k = 0 | 4 and 2 | 6.
        let (t0, t1) = (_mm256_unpacklo_ps(r0, r1), _mm256_unpackhi_ps(r0, r1));
        let (t2, t3) = (_mm256_unpacklo_ps(r2, r3), _mm256_unpackhi_ps(r2, r3));
        // wz as (w0, w1, w0, w1 | w4, w5, w4, w5) and (w2, w3, w2, w3 | w6, w7, w6, w7).
        let wzd = _mm256_castps_pd(wz);
        let wz01 = _mm256_castpd_ps(_mm256_unpacklo_pd(wzd, wzd));
        let wz23 = _mm256_castpd_ps(_mm256_unpackhi_pd(wzd, wzd));
        let l01 = lerp(wz01, t0, t1);
        let l23 = lerp(wz23, t2, t3);
        (
            _mm256_shuffle_ps::<0x44>(l01, l23),
            _mm256_shuffle_ps::<0xee>(l01, l23),
        )
    }
}

/// [`slice_pixel`] on a row with AVX2 and FMA, and the gains of [`gains_of_base`] in the same
/// loop: eight pixels' eight (sum, count) values by sixteen 16-byte loads ([`slice_lerp8`];
/// the loads are what a pixel costs here), the lerps as `a + w (b - a)` by fused
/// multiply-adds. Not-finite `v` needs no mask for the slice: `max` sends a NaN coordinate
/// to 0 (its second operand) and the clamps keep +-inf in range, so such lanes read valid
/// cells; their gain is set to 0.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn slice_gains_avx2(
    k: &SliceK,
    slice: &[f32],
    col_lo: &[u32],
    col_off: &[u32],
    col_w: &[f32],
    (scale, offset): (f32, f32),
    log: &[f32],
    out: &mut [f32],
) {
    use std::arch::x86_64::*;
    let w = log.len().min(out.len()).min(col_lo.len()).min(col_w.len());
    let w = w.min(col_off.len());
    let w8 = w & !7;
    let mut x = 0;
    // SAFETY (whole block): every load and store is at x..x + 8 <= w of slices at least w
    // long; every 16-byte slice load (at i and i + 2 gz, i = x0 2 gz + 2 z0 with `col_off`
    // = x0 2 gz) ends within slice.len() by `slice_fits` (checked by the caller): x0 <=
    // max_x0, 0 <= z0 <= gz - 2 because 0 <= fz <= zmax < gz - 1.
    unsafe {
        // fz = (v - lo) / sigma_r + PAD as one multiply-add.
        let inv_r = _mm256_set1_ps(k.inv_r);
        let z_off = _mm256_set1_ps(PAD as f32 - k.lo * k.inv_r);
        let zero = _mm256_setzero_ps();
        let zmax = _mm256_set1_ps(k.zmax);
        let minw = _mm256_set1_ps(MIN_WEIGHT);
        // exp2's constants, hidden from constant folding: held in registers or read as
        // memory operands instead of re-broadcast at every use (11 instructions per 8 pixels).
        let c = fastmath::EXP2_C;
        let kc: [__m256; 9] = std::hint::black_box(
            [
                -126.0,
                127.0,
                fastmath::ROUND_MAGIC,
                c[0],
                c[1],
                c[2],
                c[3],
                c[4],
                c[5],
            ]
            .map(|v| _mm256_set1_ps(v)),
        );
        let minw = std::hint::black_box(minw);
        let scale_v = _mm256_set1_ps(scale);
        let offset_v = _mm256_set1_ps(offset);
        let p = slice.as_ptr();
        while x < w8 {
            let v = _mm256_loadu_ps(log.as_ptr().add(x));
            let fz = _mm256_fmadd_ps(v, inv_r, z_off);
            let fz = _mm256_min_ps(_mm256_max_ps(fz, zero), zmax);
            let z0 = _mm256_cvttps_epi32(fz);
            let wz = _mm256_sub_ps(fz, _mm256_cvtepi32_ps(z0));
            let off = _mm256_loadu_si256(col_off.as_ptr().add(x) as *const __m256i);
            let wx = _mm256_loadu_ps(col_w.as_ptr().add(x));
            let i = _mm256_add_epi32(off, _mm256_add_epi32(z0, z0));
            let mut ii = [0u32; 8];
            _mm256_storeu_si256(ii.as_mut_ptr() as *mut __m256i, i);
            let (num, den) = slice_lerp8(p, &ii, k.gz2, wx, wz);
            let ok = _mm256_cmp_ps::<_CMP_GT_OQ>(den, minw);
            let base = _mm256_blendv_ps(v, _mm256_div_ps(num, den), ok);
            // The gain's exponent (base 2), then `fastmath::exp2_with::<Avx2>`'s operations
            // on the eight lanes (max/min return their second operand on NaN: -126, as its
            // selects).
            let x2 = _mm256_fmadd_ps(base, scale_v, offset_v);
            let x2 = _mm256_min_ps(_mm256_max_ps(x2, kc[0]), kc[1]);
            let big = _mm256_add_ps(x2, kc[2]);
            let f = _mm256_sub_ps(x2, _mm256_sub_ps(big, kc[2]));
            let mut pe = kc[3 + 5];
            for j in (0..5).rev() {
                pe = _mm256_fmadd_ps(pe, f, kc[3 + j]);
            }
            let ex = _mm256_add_epi32(
                _mm256_sub_epi32(
                    _mm256_castps_si256(big),
                    _mm256_set1_epi32(fastmath::ROUND_MAGIC_BITS),
                ),
                _mm256_set1_epi32(127),
            );
            let e = _mm256_mul_ps(pe, _mm256_castsi256_ps(_mm256_slli_epi32::<23>(ex)));
            // v - v is 0 for finite v, NaN for +-inf and NaN (no constants held for the test).
            let finite = _mm256_cmp_ps::<_CMP_EQ_OQ>(_mm256_sub_ps(v, v), zero);
            let g = _mm256_and_ps(e, finite);
            _mm256_storeu_ps(out.as_mut_ptr().add(x), g);
            x += 8;
        }
    }
    let (log, out) = (&log[x..w], &mut out[x..w]);
    slice_base_generic(k, slice, &col_lo[x..w], &col_w[x..w], log, out);
    gains_of_base(Isa::Avx2, scale, offset, log, out);
}

multiversion! {
    /// [`slice_pixel`] on a row, auto-vectorised where the loads allow (SSE4.1, NEON).
    fn slice_base_auto(k: &SliceK, slice: &[f32], col_lo: &[u32], col_w: &[f32], log: &[f32], out: &mut [f32]) {
        slice_base_generic(k, slice, col_lo, col_w, log, out)
    }
}

multiversion_ops! {
    /// `gain = 10^((c - 1) base - c max_base)` (0 where `log` is not finite), in place, as
    /// `2^(scale base + offset)` with `scale` and `offset` the exponent's terms times
    /// log2(10) (one multiply-add a lane).
    fn gains_of_base<O>(scale: f32, offset: f32, log: &[f32], out: &mut [f32]) {
        for (o, &v) in out.iter_mut().zip(log) {
            let g = fastmath::exp2_with::<O>(O::madd(scale, *o, offset));
            *o = if v.is_finite() { g } else { 0.0 };
        }
    }
}

/// The gains of a row from its slice with `isa` (callers check [`slice_fits`] first;
/// `col_off[x]` is `col_lo[x] * k.gz2`; `exp2` is [`gains_of_base`]'s `(scale, offset)`).
#[allow(clippy::too_many_arguments)]
fn slice_gains(
    isa: Isa,
    k: &SliceK,
    slice: &[f32],
    col_lo: &[u32],
    col_off: &[u32],
    col_w: &[f32],
    exp2: (f32, f32),
    log: &[f32],
    out: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    if isa == Isa::Avx512 && isa.is_supported() {
        // SAFETY: the CPU has AVX-512 F/BW/DQ/VL, AVX2 and FMA (checked); the bounds are the
        // caller's `slice_fits`.
        unsafe {
            super::durand_avx512::slice_gains_avx512(
                k, slice, col_lo, col_off, col_w, exp2, log, out,
            )
        };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if isa.without_avx512() == Isa::Avx2
        && isa.is_supported()
        && std::arch::is_x86_feature_detected!("fma")
    {
        // SAFETY: the CPU has AVX2 and FMA (checked); the bounds are the caller's
        // `slice_fits`.
        unsafe { slice_gains_avx2(k, slice, col_lo, col_off, col_w, exp2, log, out) };
        return;
    }
    // Only the AVX2 loop takes the column offsets.
    let _ = col_off;
    slice_base_auto(isa, k, slice, col_lo, col_w, log, out);
    gains_of_base(isa, exp2.0, exp2.1, log, out);
}

multiversion! {
    /// The splat cell of every sample of one row: value slot `row_off + col_off[k] + 2 z`,
    /// the range coordinate clamped to [PAD, zmax] (NaN and -inf to PAD) and rounded to the
    /// nearest cell (ties to even) by magic-number rounding (no float-to-int conversion);
    /// `trash` where the sample is not finite. A plain lane loop: it vectorises.
    #[allow(clippy::too_many_arguments)]
    fn splat_cells(row: &[f32], col_off: &[u32], row_off: u32, lo: f32, inv_r: f32, zmax: f32, trash: u32, idx: &mut [u32]) {
        for ((d, &v), &c) in idx.iter_mut().zip(row).zip(col_off) {
            let z = (v - lo) * inv_r + PAD as f32;
            let z = if z > PAD as f32 { z } else { PAD as f32 };
            let z = if z < zmax { z } else { zmax };
            let i = row_off + c + 2 * fastmath::round_small(z);
            *d = if v.is_finite() { i } else { trash };
        }
    }
}

impl ToneMap for Durand {
    fn name(&self) -> &'static str {
        "durand"
    }

    fn analyse(&mut self, input: &ToneInput<'_>) {
        let st = input.stats;
        if st.count == 0 || input.width != self.width || input.height != self.height {
            self.empty = true;
            return;
        }
        self.empty = false;
        let sr = self.params.sigma_range as f32;
        let span = ((st.log_max - st.log_min) / sr).ceil().max(0.0) as usize + 1;
        let nz = span.min(MAX_RANGE_CELLS);
        self.lo = st.log_max - (nz - 1) as f32 * sr;
        self.lo = self.lo.max(st.log_min.min(st.log_max));
        self.gz = nz + 2 * PAD;
        for (o, &x0) in self.col_off.iter_mut().zip(&self.col_lo) {
            *o = x0 * (2 * self.gz) as u32;
        }
        // Splat: one grid per thread over its sample rows (the renderer computed the samples
        // at this operator's step).
        let step = input.step;
        let h = self.height;
        let sw = input.sample_width();
        let sh = h.div_ceil(step);
        if input.samples.len() < sw * sh {
            self.empty = true;
            return;
        }
        let rows = sh.div_ceil(self.threads);
        let (gx, gz, lo, inv_r) = (self.gx, self.gz, self.lo, self.inv_sigma_r);
        let zmax = (nz - 1 + PAD) as f32;
        let (col_near, row_near) = (&self.col_near_samp, &self.row_near);
        if step != self.step || col_near.len() < sw {
            self.empty = true;
            return;
        }
        let log = input.samples;
        let mut jobs: heapless::Vec<SplatJob<'_>, { bands::MAX_BANDS }> = heapless::Vec::new();
        for (t, (grid, idx)) in self.splats.iter_mut().zip(&mut self.splat_idx).enumerate() {
            let r0 = (t * rows).min(sh);
            // Cannot fail: one job per thread, threads <= MAX_BANDS.
            let _ = jobs.push(SplatJob {
                grid,
                idx,
                rows: r0..((t + 1) * rows).min(sh),
            });
        }
        // Every ISA computes the same cells (plain f32 operations, no fused multiply-add), so
        // the splat takes the best one this CPU has: `ToneInput` carries no ISA.
        let isa = Isa::detect();
        let trash = self.trash as u32;
        let col_off = &mut self.col_off_samp[..sw];
        for (o, &cx) in col_off.iter_mut().zip(col_near) {
            *o = cx * (2 * gz) as u32;
        }
        let col_off = &self.col_off_samp[..sw];
        bands::run(&mut jobs, self.threads, |job| {
            for sy in job.rows.clone() {
                let yi = row_near[sy * step] as usize;
                let row = &log[sy * sw..(sy + 1) * sw];
                let idx = &mut job.idx[..sw];
                let row_off = (yi * gx * gz * 2) as u32;
                splat_cells(isa, row, col_off, row_off, lo, inv_r, zmax, trash, idx);
                // One read-modify-write per sample, with no branch: adding runs of samples
                // in registers and writing a cell once per run (as first written) paid a
                // branch per sample that mispredicted on a third of them (the samples of a
                // textured scene change cell every 2-3 samples: 20k mispredictions a frame
                // at 1320x736, callgrind's branch simulation), more than the adds chained
                // through memory cost. Samples that take no part go to the trash slot.
                for (&i, &v) in idx.iter().zip(row) {
                    let i = i as usize;
                    // One bounds check for the pair (the slice's length is then known).
                    let cell = &mut job.grid[i..i + 2];
                    cell[0] += v;
                    cell[1] += 1.0;
                }
            }
        });
        drop(jobs);
        self.reduce_and_blur();
        // Base range: tails of the count-weighted histogram of cell base values.
        let n = self.gx * self.gy * self.gz * 2;
        let h0 = self.lo - (PAD as f32 + 1.0) * sr;
        self.base_hist.fill(0.0);
        let mut total = 0.0f32;
        for i in (0..n).step_by(2) {
            let count = self.raw[i + 1];
            let den = self.blur_a[i + 1];
            if count <= 0.0 || den <= MIN_WEIGHT {
                continue;
            }
            let b = self.blur_a[i] / den;
            let k = (((b - h0) / BASE_BIN_LOG10) as usize).min(BASE_BINS - 1);
            self.base_hist[k] += count;
            total += count;
        }
        let point = |target: f32| {
            let mut acc = 0.0f32;
            for (k, &c) in self.base_hist.iter().enumerate() {
                acc += c;
                if acc >= target {
                    return h0 + (k as f32 + 0.5) * BASE_BIN_LOG10;
                }
            }
            h0 + (BASE_BINS as f32 - 0.5) * BASE_BIN_LOG10
        };
        let (bmin, bmax) = (point(BASE_TAIL * total), point((1.0 - BASE_TAIL) * total));
        let hi = self.max_anchor.update(f64::from(bmax), input.dt_s);
        let lo = self.min_anchor.update(f64::from(bmin), input.dt_s);
        let range = hi - lo;
        let c = if range > 0.0 {
            (self.params.target_contrast_log10 / range).min(self.params.max_compression)
        } else {
            self.params.max_compression
        };
        self.compression = c as f32;
        self.offset = (c * hi) as f32;
    }

    fn sample_step(&self) -> usize {
        self.step
    }

    fn scratch_len(&self) -> usize {
        self.slice_len()
    }

    fn gains_row(
        &self,
        isa: Isa,
        y: usize,
        _lum: &[f32],
        log_lum: &[f32],
        scratch: &mut [f32],
        out: &mut [f32],
    ) {
        let (cm1, offset) = (self.compression - 1.0, self.offset);
        if isa == Isa::Scalar || scratch.len() < self.slice_len() || self.empty {
            // The per-pixel reference: trilinear interpolation in the grid itself.
            self.base_row(y, log_lum, out);
            for g in out.iter_mut() {
                let b = *g;
                *g = if b.is_finite() {
                    fastmath::exp10(cm1 * b - offset)
                } else {
                    0.0
                };
            }
            return;
        }
        let n = self.gx * self.gz * 2;
        let slice = &mut scratch[..n];
        self.slice_row(isa, y, slice);
        let k = SliceK {
            gz2: self.gz * 2,
            lo: self.lo,
            inv_r: self.inv_sigma_r,
            zmax: (self.gz - 1) as f32 - 1e-3,
        };
        let w = log_lum.len().min(out.len()).min(self.width);
        let (col_lo, col_off, col_w, log, out) = (
            &self.col_lo[..w],
            &self.col_off[..w],
            &self.col_w[..w],
            &log_lum[..w],
            &mut out[..w],
        );
        if !slice_fits(&k, slice, self.col_lo_max) {
            out.fill(0.0);
            return;
        }
        let l2 = std::f32::consts::LOG2_10;
        let exp2 = (cm1 * l2, -offset * l2);
        slice_gains(isa, &k, slice, col_lo, col_off, col_w, exp2, log, out);
    }

    fn reset(&mut self) {
        self.max_anchor.reset();
        self.min_anchor.reset();
    }
}

/// The brute-force bilateral filter of a log10 plane (the reference the grid is measured
/// against): Gaussian spatial weights of sigma `sigma_s` px truncated at 3 sigma, Gaussian
/// range weights of sigma `sigma_r`; non-finite samples take no part and give `-inf`.
pub fn bilateral_reference(
    log_lum: &[f32],
    width: usize,
    height: usize,
    sigma_s: f64,
    sigma_r: f64,
) -> Vec<f32> {
    let r = (3.0 * sigma_s).ceil() as isize;
    let ks: Vec<f64> = (-r..=r)
        .map(|d| (-(d * d) as f64 / (2.0 * sigma_s * sigma_s)).exp())
        .collect();
    let mut out = vec![f32::NEG_INFINITY; width * height];
    for y in 0..height as isize {
        for x in 0..width as isize {
            let c = log_lum[y as usize * width + x as usize];
            if !c.is_finite() {
                continue;
            }
            let (mut num, mut den) = (0.0f64, 0.0f64);
            for dy in -r..=r {
                let yy = y + dy;
                if yy < 0 || yy >= height as isize {
                    continue;
                }
                for dx in -r..=r {
                    let xx = x + dx;
                    if xx < 0 || xx >= width as isize {
                        continue;
                    }
                    let v = log_lum[yy as usize * width + xx as usize];
                    if !v.is_finite() {
                        continue;
                    }
                    let dr = f64::from(v - c);
                    let w = ks[(dy + r) as usize]
                        * ks[(dx + r) as usize]
                        * (-dr * dr / (2.0 * sigma_r * sigma_r)).exp();
                    num += w * f64::from(v);
                    den += w;
                }
            }
            out[y as usize * width + x as usize] = (num / den) as f32;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::render::tonemap::ToneStats;

    /// A log10 luminance test image: a 2.5-decade step edge (a window in a dark room), a
    /// smooth gradient, fine texture of +-0.1 decade and a few black (excluded) pixels.
    fn scene(w: usize, h: usize) -> Vec<f32> {
        scene_with_noise(w, h, 99)
    }

    /// [`scene`] with the texture's generator started at `seed`.
    fn scene_with_noise(w: usize, h: usize, seed: u32) -> Vec<f32> {
        let mut s = seed;
        (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f32, (i / w) as f32);
                s = s.wrapping_mul(1664525).wrapping_add(1013904223);
                let noise = ((s >> 8) as f32 / 16_777_216.0 - 0.5) * 0.2;
                if i % 997 == 0 {
                    return f32::NEG_INFINITY;
                }
                let window = if x > 0.55 * w as f32 && y < 0.5 * h as f32 {
                    2.5
                } else {
                    0.0
                };
                -1.0 + 1.5 * x / w as f32 + 0.5 * (y / h as f32 * 6.0).sin() + window + noise
            })
            .collect()
    }

    /// Analyses the full-resolution log plane `log` the way the renderer does: subsampled at
    /// the operator's step, statistics over the samples.
    fn analyse(d: &mut Durand, w: usize, h: usize, log: &[f32], dt: Option<f64>) {
        let step = d.sample_step();
        let mut samples = Vec::new();
        let mut stats = ToneStats::default();
        for y in (0..h).step_by(step) {
            for x in (0..w).step_by(step) {
                let v = log[y * w + x];
                samples.push(v);
                if v.is_finite() {
                    stats.add(v);
                }
            }
        }
        d.analyse(&ToneInput {
            width: w,
            height: h,
            samples: &samples,
            step,
            stats,
            dt_s: dt,
            threads: 1,
        });
    }

    fn base_errors(d: &Durand, log: &[f32], w: usize, h: usize) -> (f64, f64) {
        let want = bilateral_reference(log, w, h, f64::from(d.sigma_spatial_px()), 0.4);
        let mut row = vec![0.0f32; w];
        let mut errs = Vec::new();
        for y in 0..h {
            d.base_row(y, &log[y * w..(y + 1) * w], &mut row);
            for x in 0..w {
                let (g, r) = (row[x], want[y * w + x]);
                if r.is_finite() {
                    errs.push(f64::from((g - r).abs()));
                }
            }
        }
        errs.sort_by(f64::total_cmp);
        let mean = errs.iter().sum::<f64>() / errs.len() as f64;
        (mean, errs[errs.len() * 99 / 100])
    }

    #[test]
    fn grid_bilateral_is_close_to_the_brute_force_one() {
        // 320 x 240, sigma 2% of 320 = 6.4 px.
        let (w, h) = (320, 240);
        let log = scene(w, h);
        for step in [1, 2] {
            let params = DurandParams {
                splat_step: Some(step),
                ..DurandParams::default()
            };
            let mut d = Durand::new(w, h, 1, params).unwrap();
            analyse(&mut d, w, h, &log, None);
            let (mean, p99) = base_errors(&d, &log, w, h);
            println!("bilateral grid (splat step {step}) vs brute force: mean |error| {mean:.4} log10, p99 {p99:.4}");
            // Measured: mean 0.0034, p99 0.012 (step 1); 0.0052, 0.019 (step 2). The pixels
            // next to the edge dominate the tail.
            assert!(mean < 0.01, "mean {mean}");
            assert!(p99 < 0.04, "p99 {p99}");
        }
        // The filter keeps the edge: base on either side of the window's edge differs by
        // most of the 2.5-decade step (a plain blur of this sigma would give about half).
        let d = {
            let mut d = Durand::new(w, h, 1, DurandParams::default()).unwrap();
            analyse(&mut d, w, h, &log, None);
            d
        };
        let mut row = vec![0.0f32; w];
        let y = 60;
        d.base_row(y, &log[y * w..(y + 1) * w], &mut row);
        let (inside, outside) = (
            row[(0.55 * w as f32) as usize + 8],
            row[(0.55 * w as f32) as usize - 8],
        );
        assert!(inside - outside > 2.2, "{inside} {outside}");
    }

    /// The brute-force bilateral of [`bilateral_reference`] at one pixel.
    fn bilateral_at(log: &[f32], w: usize, h: usize, sigma_s: f64, x: usize, y: usize) -> f64 {
        let r = (3.0 * sigma_s).ceil() as usize;
        let c = f64::from(log[y * w + x]);
        let (mut num, mut den) = (0.0f64, 0.0f64);
        for yy in y.saturating_sub(r)..(y + r + 1).min(h) {
            let dy = yy as f64 - y as f64;
            for xx in x.saturating_sub(r)..(x + r + 1).min(w) {
                let v = log[yy * w + xx];
                if !v.is_finite() {
                    continue;
                }
                let (dx, dr) = (xx as f64 - x as f64, f64::from(v) - c);
                let wt = (-(dx * dx + dy * dy) / (2.0 * sigma_s * sigma_s)
                    - dr * dr / (2.0 * 0.4 * 0.4))
                    .exp();
                num += wt * f64::from(v);
                den += wt;
            }
        }
        num / den
    }

    #[test]
    fn grid_bilateral_at_the_benchmark_size_is_close_to_the_brute_force_one() {
        // 1320 x 736 (sigma 26.4 px), the brute force on every 24th pixel of every 24th row;
        // the automatic splat step here is 4 (2 at 320x240).
        let (w, h) = (1320, 736);
        let auto = Durand::new(w, h, 1, DurandParams::default()).unwrap();
        assert_eq!(auto.sample_step(), 4);
        let small = Durand::new(320, 240, 1, DurandParams::default()).unwrap();
        assert_eq!(small.sample_step(), 2);
        let log = scene(w, h);
        // The same scene with other noise: how much the base moves between two frames.
        let other = scene_with_noise(w, h, 12345);
        let sigma = f64::from(auto.sigma_spatial_px());
        let at: Vec<(usize, usize)> = (5..h)
            .step_by(24)
            .flat_map(|y| (7..w).step_by(24).map(move |x| (x, y)))
            .filter(|&(x, y)| log[y * w + x].is_finite())
            .collect();
        let want: Vec<f64> = at
            .iter()
            .map(|&(x, y)| bilateral_at(&log, w, h, sigma, x, y))
            .collect();
        let stats = |mut e: Vec<f64>| {
            e.sort_by(f64::total_cmp);
            (
                e.iter().sum::<f64>() / e.len() as f64,
                e[e.len() * 99 / 100],
            )
        };
        for step in [1, 2, 4, 8] {
            let params = DurandParams {
                splat_step: Some(step),
                ..DurandParams::default()
            };
            let mut d = Durand::new(w, h, 1, params).unwrap();
            let bases = |d: &Durand, log: &[f32]| {
                let mut row = vec![0.0f32; w];
                let mut out = Vec::with_capacity(at.len());
                let mut last = usize::MAX;
                for &(x, y) in &at {
                    if y != last {
                        d.base_row(y, &log[y * w..(y + 1) * w], &mut row);
                        last = y;
                    }
                    out.push(f64::from(row[x]));
                }
                out
            };
            analyse(&mut d, w, h, &other, None);
            let b_other = bases(&d, &other);
            analyse(&mut d, w, h, &log, None);
            let b = bases(&d, &log);
            let (mean, p99) = stats(b.iter().zip(&want).map(|(g, r)| (g - r).abs()).collect());
            let (moved, moved99) =
                stats(b.iter().zip(&b_other).map(|(g, o)| (g - o).abs()).collect());
            println!(
                "bilateral grid at 1320x736 (splat step {step}) vs brute force: mean |error| \
                 {mean:.4} log10, p99 {p99:.4}; base moved by other noise: mean {moved:.4}, \
                 p99 {moved99:.4}"
            );
            // Measured: mean 0.0049, p99 0.0173 (step 1); 0.0050, 0.0188 (2); 0.0053, 0.0211
            // (4); 0.0065, 0.0281 (8). Moved: 0.0030 / 0.0032 / 0.0040 / 0.0064 mean.
            assert!(mean < 0.01, "mean {mean}");
            assert!(p99 < 0.04, "p99 {p99}");
            if step <= 4 {
                assert!(moved < 0.005, "moved {moved}");
            }
        }
    }

    #[test]
    fn base_is_compressed_to_the_target_contrast_and_detail_is_kept() {
        let (w, h) = (320, 240);
        let log = scene(w, h);
        let lum: Vec<f32> = log.iter().map(|v| 10f32.powf(*v)).collect();
        let mut d = Durand::new(w, h, 1, DurandParams::default()).unwrap();
        analyse(&mut d, w, h, &log, None);
        let (bmin, bmax) = d.base_range().unwrap();
        // The scene's base spans about 4.5 decades (gradient, wave, window).
        assert!(bmax - bmin > 3.5 && bmax - bmin < 5.5, "{bmin} {bmax}");
        let mut g = vec![0.0f32; w];
        let mut scratch = vec![0.0f32; d.scratch_len()];
        let mut base = vec![0.0f32; w];
        let (mut out_min, mut out_max) = (f32::INFINITY, f32::NEG_INFINITY);
        for y in 0..h {
            let lr = &log[y * w..(y + 1) * w];
            d.gains_row(
                Isa::detect(),
                y,
                &lum[y * w..(y + 1) * w],
                lr,
                &mut scratch,
                &mut g,
            );
            d.base_row(y, lr, &mut base);
            for x in 0..w {
                if !lr[x].is_finite() {
                    assert_eq!(g[x], 0.0);
                    continue;
                }
                // out = c (base - max) + detail, in log10.
                let out = (lum[y * w + x] * g[x]).log10();
                let c = 5f64.log10() / (bmax - bmin);
                let want = c * (f64::from(base[x]) - bmax) + f64::from(lr[x] - base[x]);
                assert!((f64::from(out) - want).abs() < 1e-3, "{out} {want}");
                out_min = out_min.min(base[x]);
                out_max = out_max.max(base[x]);
            }
        }
        assert!(out_max - out_min > 3.0);
    }

    #[test]
    fn static_noisy_scene_does_not_flicker() {
        // The same scene with fresh noise every frame at 30 fps: the output anchor (and so
        // every pixel's gain) must hold still. Unsmoothed, the anchor follows each frame's
        // noisy extremes.
        let (w, h) = (160, 120);
        let clean = scene(w, h);
        let jitter = |smooth: bool| {
            let params = DurandParams {
                tau_s: if smooth { DEFAULT_TAU_S } else { 0.0 },
                sigma_spatial_px: Some(3.2),
                ..DurandParams::default()
            };
            let mut d = Durand::new(w, h, 1, params).unwrap();
            let mut s = 7u32;
            let mut offsets = Vec::new();
            for f in 0..60 {
                let log: Vec<f32> = clean
                    .iter()
                    .map(|v| {
                        s = s.wrapping_mul(1664525).wrapping_add(1013904223);
                        v + ((s >> 8) as f32 / 16_777_216.0 - 0.5) * 0.2
                    })
                    .collect();
                analyse(&mut d, w, h, &log, (f > 0).then_some(1.0 / 30.0));
                let (lo, hi) = d.base_range().unwrap();
                if f >= 30 {
                    offsets.push((lo, hi));
                }
            }
            // Largest frame-to-frame change of the mapping's anchor (max base), log10.
            offsets
                .windows(2)
                .map(|p| (p[1].1 - p[0].1).abs().max((p[1].0 - p[0].0).abs()))
                .fold(0.0, f64::max)
        };
        let (smooth, raw) = (jitter(true), jitter(false));
        println!("frame-to-frame anchor change: smoothed {smooth:.5}, unsmoothed {raw:.5} log10");
        // 0.004 log10 = 0.9% luminance: under half an 8-bit sRGB code at mid grey (one code
        // there is about 2%), with per-pixel noise of +-0.1 decade (+-26%).
        assert!(smooth < 0.004, "{smooth}");
        assert!(smooth < raw / 3.0, "{smooth} vs {raw}");
    }

    #[test]
    fn bad_parameters_are_errors() {
        let p = DurandParams::default();
        assert!(Durand::new(
            10,
            10,
            1,
            DurandParams {
                sigma_range: 0.0,
                ..p
            }
        )
        .is_err());
        assert!(Durand::new(
            10,
            10,
            1,
            DurandParams {
                splat_step: Some(0),
                ..p
            }
        )
        .is_err());
        assert!(Durand::new(10, 10, 0, p).is_err());
        assert!(Durand::new(0, 10, 1, p).is_err());
    }
}
