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
//! per 0.4 decade, and it is splatted from a quarter of the pixels (the renderer hands
//! [`ToneMap::analyse`] only the samples it asks for with [`ToneMap::sample_step`]). Both
//! errors are measured in `grid_bilateral_is_close_to_the_brute_force_one`.
//!
//! Slicing per row ([`ToneMap::gains_row`]): the grid is first interpolated to the row (one
//! x-z slice, linear in y), then each pixel interpolates the four (sum, count) pairs around
//! it in x and z (with AVX2: 16-byte loads of each pixel's two (sum, count) pairs and a
//! transpose, `quads`). [`Durand::base_row`] (trilinear
//! in the grid itself) is the per-pixel reference, and what `Isa::Scalar` runs.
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
use super::simd::multiversion;
use super::tonemap::{check_tau, Anchor, ToneInput, ToneMap, DEFAULT_TAU_S};
use crate::isa::Isa;

/// Cells of padding around the grid on every axis: the 5-tap blur reaches two cells.
const PAD: usize = 2;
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
const MIN_WEIGHT: f32 = 1e-6;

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
    /// Splat every n-th pixel of every n-th row (2: a quarter of the pixels; the grid's cells
    /// are tens of pixels wide, so subsampling changes the base by far less than 0.01 log10).
    pub splat_step: usize,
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
            splat_step: 2,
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
        if !(1..=16).contains(&self.splat_step) {
            return Err(PipelineError::value(
                "durand.splat_step",
                format!("{}; expected 1 to 16", self.splat_step),
            ));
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
    /// Per thread: one sample row's grid index (value slot) per sample, `u32::MAX` where
    /// the sample takes no part.
    splat_idx: Vec<Vec<u32>>,
    /// The nearest spatial cell of every sample column (every `splat_step`-th column).
    col_near_samp: Vec<u32>,
    raw: Vec<f32>,
    blur_a: Vec<f32>,
    blur_b: Vec<f32>,
    /// Nearest spatial cell of every row (splat), and the lower cell and weight of every
    /// column (slice).
    row_near: Vec<u32>,
    col_lo: Vec<u32>,
    col_w: Vec<f32>,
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
        let inv = 1.0 / sigma_s;
        let cells = |n: usize| ((n - 1) as f32 * inv).ceil() as usize + 1 + 2 * PAD;
        let (gx, gy) = (cells(width), cells(height));
        let gz_max = MAX_RANGE_CELLS + 2 * PAD;
        let size = gx * gy * gz_max * 2;
        let near = |i: usize| ((i as f32 * inv).round() as usize + PAD) as u32;
        Ok(Durand {
            params,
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
            splats: (0..threads).map(|_| vec![0.0; size]).collect(),
            splat_idx: (0..threads)
                .map(|_| vec![0; width.div_ceil(params.splat_step)])
                .collect(),
            col_near_samp: (0..width).step_by(params.splat_step).map(near).collect(),
            raw: vec![0.0; size],
            blur_a: vec![0.0; size],
            blur_b: vec![0.0; size],
            row_near: (0..height).map(near).collect(),
            col_lo: (0..width)
                .map(|x| (x as f32 * inv).floor() as u32 + PAD as u32)
                .collect(),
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
    fn slice_row(&self, y: usize, out: &mut [f32]) {
        let fy = y as f32 * self.inv_sigma_s;
        let y0 = fy.floor() as usize + PAD;
        let wy = fy - fy.floor();
        let n = self.gx * self.gz * 2;
        let g = &self.blur_a;
        let (a, b) = (&g[y0 * n..(y0 + 1) * n], &g[(y0 + 1) * n..(y0 + 2) * n]);
        for ((o, &a), &b) in out[..n].iter_mut().zip(a).zip(b) {
            *o = (1.0 - wy) * a + wy * b;
        }
    }

    /// Sums the per-thread grids into `raw` and blurs it into `blur_a`.
    fn reduce_and_blur(&mut self) {
        let n = self.gx * self.gy * self.gz * 2;
        let (raw, splats) = (&mut self.raw[..n], &mut self.splats);
        raw.fill(0.0);
        for s in splats.iter_mut() {
            for (r, v) in raw.iter_mut().zip(&mut s[..n]) {
                *r += *v;
                *v = 0.0;
            }
        }
        let (gx, gy, gz) = (self.gx, self.gy, self.gz);
        // z, then x, then y: raw -> a -> b -> a.
        blur_axis(&self.raw[..n], &mut self.blur_a[..n], gy * gx, gz, 1);
        blur_axis(&self.blur_a[..n], &mut self.blur_b[..n], gy, gx, gz);
        blur_axis(&self.blur_b[..n], &mut self.blur_a[..n], 1, gy, gx * gz);
    }
}

/// [1 4 6 4 1] / 16 along one grid axis. The grid is `outer` independent blocks; each block is
/// a line of `len` elements along the axis, and each element is `inner` consecutive (value,
/// count) pairs (1 for the z axis, a whole z column for x, a whole x-z plane for y). Taps
/// outside the grid count as 0 (the padding cells are empty anyway).
///
/// Written as five shifted multiply-adds over each whole block (the shift of tap `t` is
/// `(t - 2) * inner` pairs), so every loop is a plain contiguous one that vectorises.
fn blur_axis(src: &[f32], dst: &mut [f32], outer: usize, len: usize, inner: usize) {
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

/// Per-frame constants of [`slice_gains`].
struct SliceK {
    /// Floats per x column of the slice (`2 gz`).
    gz2: usize,
    lo: f32,
    inv_r: f32,
    zmax: f32,
}

/// Checks the one bound every index of [`slice_base`] relies on: `(x0 + 2) * 2 gz <=
/// slice.len()` for every column's `x0` (true by construction in `Durand::new`; checked once
/// per row so that the lane loops carry no bounds checks).
fn slice_fits(k: &SliceK, slice: &[f32], col_lo: &[u32]) -> bool {
    let max_x0 = col_lo.iter().copied().max().unwrap_or(0) as usize;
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

/// The four consecutive slice values `(a0, b0, a1, b1)` at `p + idx[k] + off` of eight pixels
/// `k`, transposed into four vectors: eight 16-byte loads, two 4x4 transposes (cheaper than
/// four gathers, which cost about five cycles each).
///
/// # Safety
/// The CPU must have AVX2; every `idx[k] + off + 4` must be within the slice at `p`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn quads(
    p: *const f32,
    idx: &[u32; 8],
    off: usize,
) -> (
    std::arch::x86_64::__m256,
    std::arch::x86_64::__m256,
    std::arch::x86_64::__m256,
    std::arch::x86_64::__m256,
) {
    use std::arch::x86_64::*;
    // SAFETY: the caller's bounds.
    unsafe {
        let ld = |k: usize| _mm_loadu_ps(p.add(idx[k] as usize + off));
        // Pixel k in the low lane, pixel k + 4 in the high one.
        let y: [__m256; 4] = std::array::from_fn(|k| {
            _mm256_insertf128_ps::<1>(_mm256_castps128_ps256(ld(k)), ld(k + 4))
        });
        let t0 = _mm256_unpacklo_ps(y[0], y[1]);
        let t1 = _mm256_unpackhi_ps(y[0], y[1]);
        let t2 = _mm256_unpacklo_ps(y[2], y[3]);
        let t3 = _mm256_unpackhi_ps(y[2], y[3]);
        (
            _mm256_shuffle_ps::<0x44>(t0, t2),
            _mm256_shuffle_ps::<0xee>(t0, t2),
            _mm256_shuffle_ps::<0x44>(t1, t3),
            _mm256_shuffle_ps::<0xee>(t1, t3),
        )
    }
}

/// [`slice_pixel`] on a row with AVX2: eight pixels' eight (sum, count) values by sixteen
/// 16-byte loads and two transposes ([`quads`]; the loads are what a pixel costs here).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn slice_base_avx2(
    k: &SliceK,
    slice: &[f32],
    col_lo: &[u32],
    col_w: &[f32],
    log: &[f32],
    out: &mut [f32],
) {
    use std::arch::x86_64::*;
    let w = log.len().min(out.len()).min(col_lo.len()).min(col_w.len());
    let mut x = 0;
    // SAFETY (whole block): every load and store is at x..x + 8 <= w of slices at least w
    // long; every 16-byte slice load (at i and i + 2 gz) ends within slice.len() by
    // `slice_fits` (checked by the caller): x0 <= max_x0, z0 <= gz - 2 because
    // fz <= zmax < gz - 1.
    unsafe {
        let lo = _mm256_set1_ps(k.lo);
        let inv_r = _mm256_set1_ps(k.inv_r);
        let pad = _mm256_set1_ps(PAD as f32);
        let zero = _mm256_setzero_ps();
        let one = _mm256_set1_ps(1.0);
        let zmax = _mm256_set1_ps(k.zmax);
        let minw = _mm256_set1_ps(MIN_WEIGHT);
        let abs_mask = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fff_ffff));
        let inf = _mm256_set1_ps(f32::INFINITY);
        let gz2 = _mm256_set1_epi32(k.gz2 as i32);
        let p = slice.as_ptr();
        while x + 8 <= w {
            let v = _mm256_loadu_ps(log.as_ptr().add(x));
            let finite = _mm256_cmp_ps::<_CMP_LT_OQ>(_mm256_and_ps(v, abs_mask), inf);
            let vv = _mm256_blendv_ps(lo, v, finite);
            let fz = _mm256_add_ps(_mm256_mul_ps(_mm256_sub_ps(vv, lo), inv_r), pad);
            let fz = _mm256_min_ps(_mm256_max_ps(fz, zero), zmax);
            let z0 = _mm256_cvttps_epi32(fz);
            let wz = _mm256_sub_ps(fz, _mm256_cvtepi32_ps(z0));
            let x0 = _mm256_loadu_si256(col_lo.as_ptr().add(x) as *const __m256i);
            let wx = _mm256_loadu_ps(col_w.as_ptr().add(x));
            let i = _mm256_add_epi32(_mm256_mullo_epi32(x0, gz2), _mm256_add_epi32(z0, z0));
            let mut ii = [0u32; 8];
            _mm256_storeu_si256(ii.as_mut_ptr() as *mut __m256i, i);
            let (a0, b0, a1, b1) = quads(p, &ii, 0);
            let (c0, d0, c1, d1) = quads(p, &ii, k.gz2);
            let uz = _mm256_sub_ps(one, wz);
            let ux = _mm256_sub_ps(one, wx);
            let lerp =
                |a: __m256, b: __m256| _mm256_add_ps(_mm256_mul_ps(uz, a), _mm256_mul_ps(wz, b));
            let num = _mm256_add_ps(
                _mm256_mul_ps(ux, lerp(a0, a1)),
                _mm256_mul_ps(wx, lerp(c0, c1)),
            );
            let den = _mm256_add_ps(
                _mm256_mul_ps(ux, lerp(b0, b1)),
                _mm256_mul_ps(wx, lerp(d0, d1)),
            );
            let ok = _mm256_cmp_ps::<_CMP_GT_OQ>(den, minw);
            let safe = _mm256_blendv_ps(one, den, ok);
            let base = _mm256_blendv_ps(v, _mm256_div_ps(num, safe), ok);
            _mm256_storeu_ps(out.as_mut_ptr().add(x), base);
            x += 8;
        }
    }
    slice_base_generic(
        k,
        slice,
        &col_lo[x..w],
        &col_w[x..w],
        &log[x..w],
        &mut out[x..w],
    );
}

multiversion! {
    /// [`slice_pixel`] on a row, auto-vectorised where the loads allow (SSE4.1, NEON).
    fn slice_base_auto(k: &SliceK, slice: &[f32], col_lo: &[u32], col_w: &[f32], log: &[f32], out: &mut [f32]) {
        slice_base_generic(k, slice, col_lo, col_w, log, out)
    }
}

multiversion! {
    /// `gain = 10^((c - 1) base - c max_base)` (0 where `log` is not finite), in place.
    fn gains_of_base(cm1: f32, offset: f32, log: &[f32], out: &mut [f32]) {
        for (o, &v) in out.iter_mut().zip(log) {
            let g = fastmath::exp10(cm1 * *o - offset);
            *o = if v.is_finite() { g } else { 0.0 };
        }
    }
}

/// The base of a row from its slice with `isa` (callers check [`slice_fits`] first).
fn slice_base(
    isa: Isa,
    k: &SliceK,
    slice: &[f32],
    col_lo: &[u32],
    col_w: &[f32],
    log: &[f32],
    out: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    if isa == Isa::Avx2 && isa.is_supported() {
        // SAFETY: the CPU has AVX2 (checked); the bounds are the caller's `slice_fits`.
        unsafe { slice_base_avx2(k, slice, col_lo, col_w, log, out) };
        return;
    }
    slice_base_auto(isa, k, slice, col_lo, col_w, log, out)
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
        // Splat: one grid per thread over its sample rows (the renderer computed the samples
        // at this operator's `splat_step`).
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
        if step != self.params.splat_step || col_near.len() < sw {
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
        bands::run(&mut jobs, self.threads, |job| {
            for sy in job.rows.clone() {
                let yi = row_near[sy * step] as usize;
                let row = &log[sy * sw..(sy + 1) * sw];
                let idx = &mut job.idx[..sw];
                // The cell of every sample, in a loop that vectorises: the range coordinate is
                // clamped to [PAD, zmax] (NaN and -inf to PAD), then rounded to the nearest
                // cell (ties to even) by magic-number rounding (no float-to-int conversion).
                let base = (yi * gx) as u32;
                for ((d, &v), &cx) in idx.iter_mut().zip(row).zip(&col_near[..sw]) {
                    let z = (v - lo) * inv_r + PAD as f32;
                    let z = if z > PAD as f32 { z } else { PAD as f32 };
                    let z = if z < zmax { z } else { zmax };
                    let zi = fastmath::round_small(z);
                    let i = ((base + cx) * gz as u32 + zi) * 2;
                    *d = if v.is_finite() { i } else { u32::MAX };
                }
                // Neighbouring samples mostly fall into the same cell: add runs in registers
                // and write a cell once per run (a read-modify-write per sample would chain
                // every add through memory).
                let (mut cell, mut sum, mut count) = (usize::MAX, 0.0f32, 0.0f32);
                for (&i, &v) in idx.iter().zip(row) {
                    if i == u32::MAX {
                        continue;
                    }
                    let i = i as usize;
                    if i != cell {
                        if cell != usize::MAX {
                            job.grid[cell] += sum;
                            job.grid[cell + 1] += count;
                        }
                        (cell, sum, count) = (i, 0.0, 0.0);
                    }
                    sum += v;
                    count += 1.0;
                }
                if cell != usize::MAX {
                    job.grid[cell] += sum;
                    job.grid[cell + 1] += count;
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
        self.params.splat_step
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
        self.slice_row(y, slice);
        let k = SliceK {
            gz2: self.gz * 2,
            lo: self.lo,
            inv_r: self.inv_sigma_r,
            zmax: (self.gz - 1) as f32 - 1e-3,
        };
        let w = log_lum.len().min(out.len()).min(self.width);
        let (col_lo, col_w, log, out) = (
            &self.col_lo[..w],
            &self.col_w[..w],
            &log_lum[..w],
            &mut out[..w],
        );
        if !slice_fits(&k, slice, col_lo) {
            out.fill(0.0);
            return;
        }
        slice_base(isa, &k, slice, col_lo, col_w, log, out);
        gains_of_base(isa, cm1, offset, log, out);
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
        let mut s = 99u32;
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
                splat_step: step,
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
        assert!(Durand::new(10, 10, 1, DurandParams { splat_step: 0, ..p }).is_err());
        assert!(Durand::new(10, 10, 0, p).is_err());
        assert!(Durand::new(0, 10, 1, p).is_err());
    }
}
