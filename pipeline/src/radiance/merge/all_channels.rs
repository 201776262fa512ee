//! The AVX2 merge of a whole chunk, all four channels and the RGBP -> LMSR matrix in one loop,
//! for the common case: every channel linear, a window of 1 to 4 exposures, the matrix wanted
//! (the fused pass, [`super::HdrMerger::merge_lmsr`] and its `_without_y` form).
//!
//! The portable path merges a chunk channel by channel (one loop each, the merged values
//! stored to the scratch and read back by a fifth loop for the matrix, a flag array per
//! channel). Here the merged R, G, B, P of 8 pixels stay in registers, go through the matrix
//! and out, the four channels' flags are ORed into one word per pixel, and the sums and the
//! matrix steps are FMAs: 25.4 -> 21.4 instructions per pixel (docs/perf.md; without FMA the
//! same loop gave 25.1, as the portable loops were already tight). The saturation flags are
//! worked out only in the blocks where some channel had no usable sample: 21.4 -> 18.0.
//!
//! Every value takes the operations of [`super::Kernel`] and `color::transform_rows` in the
//! same order, `vminps` / `vmaxps` picking the operand the scalar selects do, except that a
//! product and the sum it joins round once (FMA). So the L, M, S, R, Y differ from the scalar
//! reference's by at most `1e-6 sum_i |k_i m_i|` (each of at most 13 roundings moves a value
//! by at most 2^-24 of the terms' magnitude; measured 0.24 of the bound), and the mask and the
//! saturated count are the same: `den` is still exactly 0 where every weight is 0 and at least
//! `te_min` elsewhere (rounding is monotonic). `radiance/tests.rs` checks both on every window
//! length, with saturated pixels and row tails.

use super::{dot, Coeffs, Inputs, Kernel, LANES};
use std::arch::x86_64::*;

/// Whether [`merge_transform_linear`] takes this window: every channel linear, 1 to 4
/// exposures, and a matrix to apply.
#[inline(always)]
pub(super) fn applies<'a>(inp: &'a Inputs<'_>) -> Option<&'a Coeffs> {
    let linear = inp
        .lins
        .iter()
        .all(|l| matches!(l, super::ChannelLin::Linear));
    match &inp.coeffs {
        Some(k) if linear && (1..=4).contains(&inp.frames.len()) => Some(k),
        _ => None,
    }
}

/// Merges row `y` (a window of 1 to 4 linear exposures, see [`applies`]) and applies the
/// matrix `k`: L, M, S, R into `out`, Y into `lum` when given, the saturation bits (bit `c` for
/// channel `c`) into `mask`; returns the pixels with a bit set. `flags` is scratch: the bits
/// of a piece of the row, as 32-bit lanes, narrowed into `mask` only where one is set.
///
/// # Safety
/// The CPU must have AVX2 and FMA ([`crate::isa::Isa::Avx2`] requires both).
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn merge_row(
    inp: &Inputs<'_>,
    k: &Coeffs,
    y: usize,
    out: [&mut [f32]; 4],
    lum: Option<&mut [f32]>,
    mask: &mut [u8],
    flags: &mut [u32],
) -> usize {
    match (inp.frames.len(), lum) {
        (1, None) => clamped::<1, false>(inp, k, y, out, &mut [], mask, flags),
        (2, None) => clamped::<2, false>(inp, k, y, out, &mut [], mask, flags),
        (3, None) => clamped::<3, false>(inp, k, y, out, &mut [], mask, flags),
        (4, None) => clamped::<4, false>(inp, k, y, out, &mut [], mask, flags),
        (1, Some(l)) => clamped::<1, true>(inp, k, y, out, l, mask, flags),
        (2, Some(l)) => clamped::<2, true>(inp, k, y, out, l, mask, flags),
        (3, Some(l)) => clamped::<3, true>(inp, k, y, out, l, mask, flags),
        (4, Some(l)) => clamped::<4, true>(inp, k, y, out, l, mask, flags),
        // `applies` admits 1 to 4 exposures only.
        _ => unreachable!("the all-channel merge takes windows of 1 to 4 exposures"),
    }
}

/// [`row`] with the per-sample clamp to `max_dn` unless every exposure's samples are known to
/// be at most `max_dn` (`Inputs::capped`: the pipeline's demosaic caps its output; 3-9% of
/// the merge rows, docs/perf.md).
#[inline]
#[target_feature(enable = "avx2,fma")]
fn clamped<const N: usize, const Y: bool>(
    inp: &Inputs<'_>,
    k: &Coeffs,
    y: usize,
    out: [&mut [f32]; 4],
    lum: &mut [f32],
    mask: &mut [u8],
    flags: &mut [u32],
) -> usize {
    if inp.capped {
        row::<N, Y, false>(inp, k, y, out, lum, mask, flags)
    } else {
        row::<N, Y, true>(inp, k, y, out, lum, mask, flags)
    }
}

/// The row with `N` exposures; `Y`: write the Y row too; `C`: clamp each DN to `max_dn`.
#[inline]
#[target_feature(enable = "avx2,fma")]
fn row<const N: usize, const Y: bool, const C: bool>(
    inp: &Inputs<'_>,
    k: &Coeffs,
    y: usize,
    out: [&mut [f32]; 4],
    lum: &mut [f32],
    mask: &mut [u8],
    flags: &mut [u32],
) -> usize {
    let w = mask.len();
    let (rows, te, kern) = row_inputs::<N>(inp, y, w);
    let [o0, o1, o2, o3] = out.map(|o| &mut o[..w]);
    let lum = if Y { &mut lum[..w] } else { lum };

    let max_u16 = _mm_set1_epi16(inp.max_dn as i16);
    let max_f = _mm256_set1_ps(f32::from(inp.max_dn));
    let te_min = _mm256_set1_ps(inp.te_min);
    let te_v: [__m256; N] = std::array::from_fn(|e| _mm256_set1_ps(te[e]));
    let zero = _mm256_setzero_ps();
    // The matrix, one broadcast per coefficient (5 rows x 4), kept in memory: the loop reads
    // them as operands.
    let kv: [[__m256; 4]; 5] = k.0.map(|row| row.map(|c| _mm256_set1_ps(c)));
    let mut saturated = 0;
    let mut x0 = 0;
    while x0 < w {
        let n = flags.len().min(w - x0);
        let flags = &mut flags[..n];
        let mut any = _mm256_setzero_si256();
        let blocks = n / LANES;
        for b in 0..blocks {
            let i0 = x0 + b * LANES;
            let mut m = [zero; 4];
            // Per channel, the lanes whose `den` is 0 (no usable sample).
            let mut dz = [zero; 4];
            for c in 0..4 {
                let mut num = zero;
                let mut den = zero;
                for e in 0..N {
                    let row = rows[c][e];
                    debug_assert!(i0 + LANES <= row.len());
                    // SAFETY: `row` has `w` samples and `i0 + LANES <= x0 + n <= w`.
                    let raw = unsafe { _mm_loadu_si128(row.as_ptr().add(i0).cast()) };
                    // `Kernel::sample`: the DN clamped to `max_dn`, its hat weight, the terms.
                    let raw = if C { _mm_min_epu16(raw, max_u16) } else { raw };
                    let z = _mm256_cvtepi32_ps(_mm256_cvtepu16_epi32(raw));
                    let w = _mm256_min_ps(z, _mm256_sub_ps(max_f, z));
                    // The first sample starts the sums, as in `Kernel::fused` (no `0 + x`); the
                    // others add theirs with one rounding (FMA).
                    if e == 0 {
                        (num, den) = (_mm256_mul_ps(z, w), _mm256_mul_ps(w, te_v[e]));
                    } else {
                        num = _mm256_fmadd_ps(z, w, num);
                        den = _mm256_fmadd_ps(w, te_v[e], den);
                    }
                }
                // `Kernel::finish`: `max(den, te_min)` picks `den` where `den > te_min`, as the
                // scalar select does.
                m[c] = _mm256_div_ps(num, _mm256_max_ps(den, te_min));
                dz[c] = _mm256_cmp_ps::<_CMP_EQ_OQ>(den, zero);
            }
            let outs: [&mut [f32]; 5] = [&mut *o0, &mut *o1, &mut *o2, &mut *o3, &mut *lum];
            for (e, o) in outs.into_iter().enumerate().take(if Y { 5 } else { 4 }) {
                let ke = &kv[e];
                // `dot`'s order, ((k0 r + k1 g) + k2 b) + k3 p, each step one FMA.
                let v = _mm256_fmadd_ps(
                    ke[3],
                    m[3],
                    _mm256_fmadd_ps(
                        ke[2],
                        m[2],
                        _mm256_fmadd_ps(ke[1], m[1], _mm256_mul_ps(ke[0], m[0])),
                    ),
                );
                debug_assert!(i0 + LANES <= o.len());
                // SAFETY: every output row has `w` values, as above.
                unsafe { _mm256_storeu_ps(o.as_mut_ptr().add(i0), v) };
            }
            // `Kernel::finish`'s flag: `den == 0` and some DN not 0 (`zsum > 0`). A lane with
            // `den == 0` in any channel is rare in a lit scene (every sample black or
            // saturated), so the DNs are looked at again only in the blocks that have one,
            // instead of a `zsum` add per sample and two compares per channel in every block
            // (21.4 -> 18.0 instructions per pixel, docs/perf.md). A block with a black
            // channel (every DN 0) pays about what every block paid before.
            let none = _mm256_or_ps(_mm256_or_ps(dz[0], dz[1]), _mm256_or_ps(dz[2], dz[3]));
            let f = if _mm256_movemask_ps(none) == 0 {
                _mm256_setzero_si256()
            } else {
                let mut f = _mm256_setzero_si256();
                for (c, (dz, rc)) in dz.iter().zip(&rows).enumerate() {
                    // The lanes with a non-zero DN: `zsum > 0` (the DNs are integers >= 0, so
                    // their sum is positive exactly when one is, clamped to `max_dn` or not).
                    let mut zor = _mm_setzero_si128();
                    for row in rc {
                        // SAFETY: as the loads above.
                        let raw = unsafe { _mm_loadu_si128(row.as_ptr().add(i0).cast()) };
                        zor = _mm_or_si128(zor, raw);
                    }
                    let black = _mm256_cvtepi16_epi32(_mm_cmpeq_epi16(zor, _mm_setzero_si128()));
                    let flagged = _mm256_andnot_si256(black, _mm256_castps_si256(*dz));
                    let bit = _mm256_set1_epi32(1 << c);
                    f = _mm256_or_si256(f, _mm256_and_si256(flagged, bit));
                }
                any = _mm256_or_si256(any, f);
                f
            };
            // SAFETY: `flags` has `n` words and `i0 - x0 + LANES <= n`.
            unsafe { _mm256_storeu_si256(flags.as_mut_ptr().add(i0 - x0).cast(), f) };
        }
        let mut any = _mm256_testz_si256(any, any) == 0;
        // The last pixels of a row (widths are multiples of 4, blocks 8): the scalar kernel.
        for (j, fl) in flags.iter_mut().enumerate().skip(blocks * LANES) {
            let (m, f) = pixel(&kern, &rows, &te, x0 + j);
            put::<Y>(
                k,
                [&mut *o0, &mut *o1, &mut *o2, &mut *o3, &mut *lum],
                x0 + j,
                m,
            );
            *fl = f;
            any |= f != 0;
        }
        let mask = &mut mask[x0..x0 + n];
        if !any {
            mask.fill(0);
        } else {
            saturated += fix_flagged::<N, Y>(
                inp,
                k,
                &kern,
                &rows,
                &te,
                [&mut *o0, &mut *o1, &mut *o2, &mut *o3, &mut *lum],
                x0,
                mask,
                flags,
            );
        }
        x0 += n;
    }
    saturated
}

/// Row `y`'s per-row inputs of the all-channel kernels (this one and the AVX-512 copy): the
/// first `w` samples of each channel's row in each exposure, the exposures' `te`, and each
/// channel's scalar [`Kernel`]. Once per row (built per 768-pixel piece with
/// `array::from_fn`, the slices had cost 750 instructions a piece, 1 per pixel); inlined, so
/// that it is compiled with each kernel's target features.
#[inline(always)]
#[allow(clippy::type_complexity)]
pub(super) fn row_inputs<'a, const N: usize>(
    inp: &Inputs<'a>,
    y: usize,
    w: usize,
) -> ([[&'a [u16]; N]; 4], [f32; N], [Kernel; 4]) {
    let fr = &inp.frames[..N];
    let mut rows: [[&'a [u16]; N]; 4] = [[&[]; N]; 4];
    for (c, rc) in rows.iter_mut().enumerate() {
        for (e, r) in rc.iter_mut().enumerate() {
            *r = &fr[e].planes.planes[c].row(y)[..w];
        }
    }
    let mut te = [0.0f32; N];
    for (t, f) in te.iter_mut().zip(fr) {
        *t = f.te;
    }
    let kern: [Kernel; 4] = std::array::from_fn(|c| Kernel {
        max_dn: inp.max_dn,
        bit: 1u32 << c,
        te_min: inp.te_min,
    });
    (rows, te, kern)
}

/// The rare flagged pixels of the piece at `x0` (saturated in every exposure; `flags` and
/// `mask` are the piece's): their bits narrowed into `mask`, the bound where a channel has no
/// usable sample (`Kernel::fix_saturated`), then the matrix again, a pixel at a time. Returns
/// the flagged pixels. (Shared with the AVX-512 copy.) Inlined into each kernel's row, so
/// that it is compiled with the row's target features: as a function of its own it was built
/// for the baseline x86_64 (`f32::min` / `max` as calls), and the merge rows cost 1.4
/// instructions per pixel more on the bench's 5% saturated pixels.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(super) fn fix_flagged<const N: usize, const Y: bool>(
    inp: &Inputs<'_>,
    k: &Coeffs,
    kern: &[Kernel; 4],
    rows: &[[&[u16]; N]; 4],
    te: &[f32; N],
    outs: [&mut [f32]; 5],
    x0: usize,
    mask: &mut [u8],
    flags: &[u32],
) -> usize {
    let fr = &inp.frames[..N];
    let [o0, o1, o2, o3, lum] = outs;
    let mut saturated = 0;
    for (j, (mk, &f)) in mask.iter_mut().zip(flags.iter()).enumerate() {
        // At most 15 (four bits): the truncating cast is exact.
        *mk = f as u8;
        if f == 0 {
            continue;
        }
        saturated += 1;
        let i = x0 + j;
        let (mut m, _) = pixel(kern, rows, te, i);
        for (c, v) in m.iter_mut().enumerate() {
            if f & kern[c].bit != 0 {
                *v = (0..N)
                    .filter(|&e| rows[c][e][i] >= inp.max_dn)
                    .fold(0.0, |b: f32, e| {
                        let s = fr[e].sat[c];
                        if s > b {
                            s
                        } else {
                            b
                        }
                    });
            }
        }
        put::<Y>(k, [&mut *o0, &mut *o1, &mut *o2, &mut *o3, &mut *lum], i, m);
    }
    saturated
}

/// Pixel `i`'s L, M, S, R (and Y when `Y`) from its merged `m`, in `dot`'s order.
#[inline(always)]
fn put<const Y: bool>(k: &Coeffs, outs: [&mut [f32]; 5], i: usize, m: [f32; 4]) {
    for (e, o) in outs.into_iter().enumerate().take(if Y { 5 } else { 4 }) {
        o[i] = dot(k.0[e], m);
    }
}

/// Pixel `i` by the scalar kernel: its merged R, G, B, P (0 where flagged) and its bits.
#[inline(always)]
fn pixel<const N: usize>(
    kern: &[Kernel; 4],
    rows: &[[&[u16]; N]; 4],
    te: &[f32; N],
    i: usize,
) -> ([f32; 4], u32) {
    let mut m = [0.0f32; 4];
    let mut f = 0u32;
    for c in 0..4 {
        let kc = kern[c];
        let mut acc = kc.sample::<false>(rows[c][0][i], 0.0, te[0]);
        for e in 1..N {
            acc = kc.add::<false>(rows[c][e][i], 0.0, te[e], acc);
        }
        let (v, fl) = kc.finish(acc);
        m[c] = v;
        f |= fl;
    }
    (m, f)
}
