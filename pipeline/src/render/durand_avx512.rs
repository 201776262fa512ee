//! The Durand tone mapper's per-row slice with AVX-512 (`Isa::Avx512`): the 16-lane copy of
//! `durand::slice_gains_avx2` (each pixel's base from the four (sum, count) pairs around it in
//! the row's x-z slice, then the gain's exp2), dispatched from `durand::slice_gains`.
//!
//! The pairs come by gathers, not by the AVX2 loop's 16-byte loads: each pixel's four pairs
//! `(a0, b0)`, `(a1, b1)` (column x0, z0 and z0 + 1) and `(c0, d0)`, `(c1, d1)` (x0 + 1) are
//! 64-bit elements at offsets `i`, `i + 2`, `i + 2 gz`, `i + 2 gz + 2` floats, so eight
//! gathers of eight elements (one index vector per half, four base addresses) fetch sixteen
//! pixels' 64 floats; the x and z lerps run on the pairs with each pixel's weights in both
//! floats of its pair (one permute per weight and half), and two two-source permutes give the
//! sums and counts in pixel order. The 16-byte loads do not scale to 512 bits: LLVM builds
//! each vector of four quads from two 256-bit halves and a third shuffle, all on port 5 with
//! the lerps' shuffles, and extracts the offsets by `vpextrd`; that copy (118 instructions per
//! 16 pixels) took 2.6 ms a frame against the AVX2 loop's 1.7 (`tests::speed_of_the_avx512_slice`).
//! Nor do the gathers pay on 256 bits: the same pair gathers, four pairs per `vgatherdpd`
//! of a 256-bit vector, took 1.82 ms (the same bits), the 512-bit ones 1.13: a gather's
//! cost is not only its elements.
//!
//! The same bits as the AVX2 loop: the same operations per pixel, in the same order (the
//! lerps `a + w (b - a)` by fused multiply-adds, x then z; the division; the exp2 polynomial;
//! where AVX2 blends, for the base and the not-finite gain 0, a masked division and a
//! zero-masked multiply give the same lanes; `(bits(big) - ROUND_MAGIC_BITS) + 127` as one add
//! of the same integer). A row's last `w % 16` pixels run the AVX2 loop itself (its runs of 8
//! and its per-pixel tail), so every pixel of every row has the AVX2 path's bits
//! (`tests::avx512_slice_gives_the_avx2_bits`: random rows of widths 645, 640, 17 and 1 with
//! NaN, infinities, values beyond both ends of the grid and in empty cells; `render::tests`
//! compares every ISA with the per-pixel reference).
//!
//! Measured: the loop body is 79 instructions per 16 pixels (4.9 a pixel) against the AVX2
//! loop's 87 per 8 (10.9); `Durand::gains_row` on a 1320x736 frame's rows (the y
//! interpolation of the slice included, the same for both) 1.55-1.66 ms with AVX2, 1.12-1.13
//! with AVX-512 (least of 20, `tests::speed_of_the_avx512_slice`); in `mesopic bench` see
//! docs/perf.md, "AVX-512 slice and final step".
//! In `mesopic bench` (the fused pass, both loops on) the render rows are no faster than
//! with `--isa avx2` and the merge rows (AVX2 code under both) 2-9% slower: the 512-bit
//! instructions seem to lower the clock for the whole pass (docs/perf.md).

use std::arch::x86_64::*;

use super::durand::{slice_gains_avx2, SliceK, MIN_WEIGHT, PAD};
use super::fastmath;

/// The interpolated (value sum, count) of sixteen pixels from the row slice at `p`, `i` their
/// offsets `x0 2 gz + 2 z0` (module docs): each pixel's four (sum, count) pairs as 64-bit
/// elements, eight pixels per gather (the float offset as index, scale 4; the four pairs by
/// four base addresses), the lerps on the pairs (x, then z, as `durand::slice_lerp8`) with
/// each pixel's weights in both floats of its pair, and one permute per output into pixel
/// order.
///
/// # Safety
/// The CPU must have AVX-512 F and FMA; every `i[k] + gz2 + 4` must be within the slice at
/// `p`.
#[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx2,fma")]
#[inline]
unsafe fn slice_lerp16(
    p: *const f32,
    i: __m512i,
    gz2: usize,
    wx: __m512,
    wz: __m512,
) -> (__m512, __m512) {
    // SAFETY: the caller's bounds.
    unsafe {
        let lerp = |w: __m512, a: __m512, b: __m512| _mm512_fmadd_ps(w, _mm512_sub_ps(b, a), a);
        let bases = [p, p.add(2), p.add(gz2), p.add(gz2 + 2)].map(|b| b as *const f64);
        let half = |h: __m256i, w2x: __m512, w2z: __m512| {
            let g = bases.map(|b| _mm512_castpd_ps(_mm512_i32gather_pd::<4>(h, b)));
            let x0 = lerp(w2x, g[0], g[2]);
            let x1 = lerp(w2x, g[1], g[3]);
            lerp(w2z, x0, x1)
        };
        // Each pixel's weight in both floats of its pair.
        let dup_lo = _mm512_setr_epi32(0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 5, 5, 6, 6, 7, 7);
        let dup_hi = _mm512_add_epi32(dup_lo, _mm512_set1_epi32(8));
        let n0 = half(
            _mm512_castsi512_si256(i),
            _mm512_permutexvar_ps(dup_lo, wx),
            _mm512_permutexvar_ps(dup_lo, wz),
        );
        let n1 = half(
            _mm512_extracti64x4_epi64::<1>(i),
            _mm512_permutexvar_ps(dup_hi, wx),
            _mm512_permutexvar_ps(dup_hi, wz),
        );
        let even = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
        let odd = _mm512_add_epi32(even, _mm512_set1_epi32(1));
        (
            _mm512_permutex2var_ps(n0, even, n1),
            _mm512_permutex2var_ps(n0, odd, n1),
        )
    }
}

/// `durand::slice_gains_avx2` 16 pixels at a time (module docs): the same arguments and
/// contract, the same bits.
///
/// # Safety
/// The CPU must have AVX-512 F/BW/DQ/VL, AVX2 and FMA; the caller has checked
/// `durand::slice_fits` for this slice and row.
#[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx2,fma")]
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn slice_gains_avx512(
    k: &SliceK,
    slice: &[f32],
    col_lo: &[u32],
    col_off: &[u32],
    col_w: &[f32],
    (scale, offset): (f32, f32),
    log: &[f32],
    out: &mut [f32],
) {
    let w = log.len().min(out.len()).min(col_lo.len()).min(col_w.len());
    let w = w.min(col_off.len());
    let w16 = w & !15;
    let mut x = 0;
    // SAFETY (whole block): every load and store is at x..x + 16 <= w of slices at least w
    // long; every gathered pair (at i, i + 2, i + 2 gz and i + 2 gz + 2 floats, i = x0 2 gz
    // + 2 z0, below 2^31 as an offset into the slice) ends by i + 2 gz + 4, within
    // slice.len() by `slice_fits`: x0 <= max_x0 and 0 <= z0 <= gz - 2 because 0 <= fz <=
    // zmax < gz - 1 (the AVX2 loop's 16-byte loads reach as far).
    unsafe {
        // fz = (v - lo) / sigma_r + PAD as one multiply-add.
        let inv_r = _mm512_set1_ps(k.inv_r);
        let z_off = _mm512_set1_ps(PAD as f32 - k.lo * k.inv_r);
        let zero = _mm512_setzero_ps();
        let zmax = _mm512_set1_ps(k.zmax);
        let minw = _mm512_set1_ps(MIN_WEIGHT);
        let c = fastmath::EXP2_C;
        let (lo_x, hi_x) = (_mm512_set1_ps(-126.0), _mm512_set1_ps(127.0));
        let magic = _mm512_set1_ps(fastmath::ROUND_MAGIC);
        let cv = c.map(|v| _mm512_set1_ps(v));
        // The AVX2 loop's `(bits(big) - ROUND_MAGIC_BITS) + 127` as one add (the same
        // integer, mod 2^32).
        let bias = _mm512_set1_epi32(127i32.wrapping_sub(fastmath::ROUND_MAGIC_BITS));
        let scale_v = _mm512_set1_ps(scale);
        let offset_v = _mm512_set1_ps(offset);
        let p = slice.as_ptr();
        while x < w16 {
            let v = _mm512_loadu_ps(log.as_ptr().add(x));
            let fz = _mm512_fmadd_ps(v, inv_r, z_off);
            // max/min return their second operand on NaN: a NaN coordinate goes to 0.
            let fz = _mm512_min_ps(_mm512_max_ps(fz, zero), zmax);
            let z0 = _mm512_cvttps_epi32(fz);
            let wz = _mm512_sub_ps(fz, _mm512_cvtepi32_ps(z0));
            let off = _mm512_loadu_si512(col_off.as_ptr().add(x) as *const __m512i);
            let wx = _mm512_loadu_ps(col_w.as_ptr().add(x));
            let i = _mm512_add_epi32(off, _mm512_add_epi32(z0, z0));
            let (num, den) = slice_lerp16(p, i, k.gz2, wx, wz);
            let ok = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(den, minw);
            // num / den where the count is large enough, the pixel's own value elsewhere.
            let base = _mm512_mask_div_ps(v, ok, num, den);
            // The gain's exponent (base 2), then `fastmath::exp2_with`'s operations as in the
            // AVX2 loop (max/min return their second operand on NaN: -126).
            let x2 = _mm512_fmadd_ps(base, scale_v, offset_v);
            let x2 = _mm512_min_ps(_mm512_max_ps(x2, lo_x), hi_x);
            let big = _mm512_add_ps(x2, magic);
            let f = _mm512_sub_ps(x2, _mm512_sub_ps(big, magic));
            let mut pe = cv[5];
            for j in (0..5).rev() {
                pe = _mm512_fmadd_ps(pe, f, cv[j]);
            }
            let ex = _mm512_add_epi32(_mm512_castps_si512(big), bias);
            // v - v is 0 for finite v, NaN for +-inf and NaN: the gain is 0 there.
            let finite = _mm512_cmp_ps_mask::<_CMP_EQ_OQ>(_mm512_sub_ps(v, v), zero);
            let g =
                _mm512_maskz_mul_ps(finite, pe, _mm512_castsi512_ps(_mm512_slli_epi32::<23>(ex)));
            _mm512_storeu_ps(out.as_mut_ptr().add(x), g);
            x += 16;
        }
        // The last w % 16 pixels: the AVX2 loop (its runs of 8 and per-pixel tail), so every
        // pixel has that path's bits.
        slice_gains_avx2(
            k,
            slice,
            &col_lo[x..w],
            &col_off[x..w],
            &col_w[x..w],
            (scale, offset),
            &log[x..w],
            &mut out[x..w],
        );
    }
}

#[cfg(test)]
mod tests {
    use crate::isa::Isa;
    use crate::render::durand::{Durand, DurandParams};
    use crate::render::tonemap::{ToneInput, ToneMap, ToneStats};

    /// A small deterministic generator.
    struct Lcg(u64);

    impl Lcg {
        fn unit(&mut self) -> f32 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (self.0 >> 40) as f32 / (1u64 << 24) as f32
        }
    }

    #[test]
    #[ignore = "timing; run with --ignored --nocapture"]
    fn speed_of_the_avx512_slice() {
        let (w, h) = (1320, 736);
        let mut rng = Lcg(3);
        let mut d = Durand::new(w, h, 1, DurandParams::default()).unwrap();
        let step = d.sample_step();
        let scene: Vec<f32> = (0..w * h)
            .map(|i| {
                let x = (i % w) as f32 / w as f32;
                -1.0 + 2.0 * x + 0.2 * rng.unit()
            })
            .collect();
        let mut samples = Vec::new();
        let mut stats = ToneStats::default();
        for y in (0..h).step_by(step) {
            for x in (0..w).step_by(step) {
                samples.push(scene[y * w + x]);
                stats.add(scene[y * w + x]);
            }
        }
        d.analyse(&ToneInput {
            width: w,
            height: h,
            samples: &samples,
            step,
            stats,
            dt_s: None,
            threads: 1,
        });
        let mut scratch = vec![0.0f32; d.scratch_len()];
        let mut out = vec![0.0f32; w];
        let lum = vec![1.0f32; w];
        let mut best = [f64::INFINITY; 2];
        for _ in 0..20 {
            for (j, isa) in [Isa::Avx2, Isa::Avx512].into_iter().enumerate() {
                let t = std::time::Instant::now();
                for y in 0..h {
                    let row = &scene[y * w..(y + 1) * w];
                    d.gains_row(isa, y, &lum, row, &mut scratch, &mut out);
                }
                best[j] = best[j].min(t.elapsed().as_secs_f64() * 1e3);
            }
        }
        println!(
            "gains_row 1320x736: avx2 {:.3} ms, avx512 {:.3} ms (least of 20)",
            best[0], best[1]
        );
        // A probe of the clock after each: a fixed integer loop (no vector instructions)
        // timed right after every row's slice; slower after the 512-bit slice would mean a
        // lower clock (an AVX-512 frequency licence), which the rest of the fused pass would
        // pay. Measured: 2.06-2.21 ms after either, no difference beyond the noise.
        let mut chain = [f64::INFINITY; 2];
        for _ in 0..20 {
            for (j, isa) in [Isa::Avx2, Isa::Avx512].into_iter().enumerate() {
                let mut t_chain = 0.0;
                for y in 0..h {
                    let row = &scene[y * w..(y + 1) * w];
                    d.gains_row(isa, y, &lum, row, &mut scratch, &mut out);
                    let t = std::time::Instant::now();
                    let mut a = std::hint::black_box(1u64);
                    for _ in 0..5000 {
                        a = std::hint::black_box(a.wrapping_mul(3).wrapping_add(1));
                    }
                    std::hint::black_box(a);
                    t_chain += t.elapsed().as_secs_f64() * 1e3;
                }
                chain[j] = chain[j].min(t_chain);
            }
        }
        println!(
            "integer chain after the rows: avx2 {:.3} ms, avx512 {:.3} ms (least of 20)",
            chain[0], chain[1]
        );
    }

    #[test]
    fn avx512_slice_gives_the_avx2_bits() {
        if !Isa::Avx512.is_supported() {
            return;
        }
        let mut rng = Lcg(11);
        // Widths: runs of 16 with a tail of 5 (645), none (640), one run and 1 (17), and a
        // single pixel (1); sigma 6 px, so a run of 16 spans three columns of cells.
        for (w, h) in [(645, 40), (640, 24), (17, 9), (1, 5)] {
            let params = DurandParams {
                sigma_spatial_px: Some(6.0),
                ..DurandParams::default()
            };
            let mut d = Durand::new(w, h, 1, params).unwrap();
            // log10 luminance over 5 decades with black (-inf) pixels, then the rows to slice:
            // the same with NaN, +inf, values beyond both ends of the grid's range, and pixels
            // in cells with no samples (count below the weight floor: the pixel's own value).
            let step = d.sample_step();
            let scene: Vec<f32> = (0..w * h)
                .map(|_| {
                    if rng.unit() < 0.03 {
                        f32::NEG_INFINITY
                    } else {
                        -2.0 + 5.0 * rng.unit()
                    }
                })
                .collect();
            let mut samples = Vec::new();
            let mut stats = ToneStats::default();
            for y in (0..h).step_by(step) {
                for x in (0..w).step_by(step) {
                    let v = scene[y * w + x];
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
                dt_s: None,
                threads: 1,
            });
            let mut scratch = vec![0.0f32; d.scratch_len()];
            let (mut a, mut b) = (vec![0.0f32; w], vec![0.0f32; w]);
            for y in 0..h {
                let row: Vec<f32> = (0..w)
                    .map(|x| {
                        let u = rng.unit();
                        match (u * 40.0) as u32 {
                            0 => f32::NAN,
                            1 => f32::INFINITY,
                            2 => f32::NEG_INFINITY,
                            3 => -30.0 + rng.unit(),
                            4 => 30.0 + rng.unit(),
                            5 => -1e30,
                            _ => scene[y * w + x] + 0.3 * (rng.unit() - 0.5),
                        }
                    })
                    .collect();
                let lum: Vec<f32> = row.iter().map(|v| 10f32.powf(*v)).collect();
                d.gains_row(Isa::Avx2, y, &lum, &row, &mut scratch, &mut a);
                d.gains_row(Isa::Avx512, y, &lum, &row, &mut scratch, &mut b);
                // The slice ran (an empty analysis gives every pixel gain 0).
                if row.iter().any(|v| v.is_finite()) {
                    assert!(b.iter().any(|&g| g > 0.0), "w {w} y {y}");
                }
                for x in 0..w {
                    assert_eq!(
                        a[x].to_bits(),
                        b[x].to_bits(),
                        "w {w} y {y} x {x} log {} avx2 {} avx512 {}",
                        row[x],
                        a[x],
                        b[x]
                    );
                }
            }
        }
    }
}
