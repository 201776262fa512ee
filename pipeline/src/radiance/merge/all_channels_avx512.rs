//! The AVX-512 copy of [`super::all_channels`]: the same merge of a whole row (all four
//! channels, 1 to 4 linear exposures, the RGBP -> LMSR matrix) on blocks of 16 pixels, one
//! 512-bit vector each, for CPUs with AVX-512 F/BW/DQ/VL ([`crate::isa::Isa::Avx512`]).
//!
//! The operations are the AVX2 kernel's, lane for lane, in the same order (IEEE division and
//! the same fused multiply-adds), so L, M, S, R, Y are the AVX2 kernel's bits but in a row's
//! last `w % 8` pixels (which the AVX2 kernel merges with the scalar kernel, without FMA: there
//! they are within the same bound of the scalar reference), and the mask and the saturated
//! count are the same; `radiance/tests.rs` checks both. What the wider lanes change:
//! - half the instructions per pixel in the block loop (16 lanes per instruction);
//! - the `den == 0` tests are mask registers, ORed and tested with no vector op;
//! - the row's last pixels (widths are multiples of 4, so up to 12 past the last whole block)
//!   are one more block with masked loads and stores, instead of the scalar kernel per pixel:
//!   its missing lanes read DN 0, which merges to 0 with no flag (black), and are not stored.

use super::{all_channels, Coeffs, Inputs};
use std::arch::x86_64::*;

/// Pixels per block: one vector of 16 f32.
const LANES: usize = 16;

/// As [`super::all_channels::merge_row`], with AVX-512.
///
/// # Safety
/// The CPU must have AVX-512 F, BW, DQ and VL, AVX2 and FMA ([`crate::isa::Isa::Avx512`]
/// requires them all).
#[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx2,fma")]
pub(in crate::radiance) unsafe fn merge_row(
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
#[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx2,fma")]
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
#[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx2,fma")]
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
    let (rows, te, kern) = all_channels::row_inputs::<N>(inp, y, w);
    let [o0, o1, o2, o3] = out.map(|o| &mut o[..w]);
    let lum = if Y { &mut lum[..w] } else { lum };
    let outs: [*mut f32; 5] = [
        o0.as_mut_ptr(),
        o1.as_mut_ptr(),
        o2.as_mut_ptr(),
        o3.as_mut_ptr(),
        lum.as_mut_ptr(),
    ];

    let c = Consts {
        max_u16: _mm256_set1_epi16(inp.max_dn as i16),
        max_f: _mm512_set1_ps(f32::from(inp.max_dn)),
        te_min: _mm512_set1_ps(inp.te_min),
        te: std::array::from_fn(|e| _mm512_set1_ps(te[e])),
        k: k.0,
    };
    let mut saturated = 0;
    let mut x0 = 0;
    while x0 < w {
        let n = flags.len().min(w - x0);
        let flags = &mut flags[..n];
        let mut any = _mm512_setzero_si512();
        let blocks = n / LANES;
        for b in 0..blocks {
            let i0 = x0 + b * LANES;
            // SAFETY: `i0 + LANES <= x0 + n <= w`, the length of every input and output row,
            // and `flags` has `n` words.
            any = unsafe { block::<N, Y, C>(&c, &rows, outs, i0, !0, flags, i0 - x0, any) };
        }
        let tail = n - blocks * LANES;
        if tail > 0 {
            let i0 = x0 + blocks * LANES;
            // Lanes 0..tail (tail < 16).
            let lanes = ((1u32 << tail) - 1) as __mmask16;
            // SAFETY: the masked loads and stores touch lanes below `tail` only, which are
            // `i0..x0 + n <= w` of every row and `i0 - x0..n` of `flags`.
            any = unsafe { block::<N, Y, C>(&c, &rows, outs, i0, lanes, flags, i0 - x0, any) };
        }
        let mask = &mut mask[x0..x0 + n];
        if _mm512_test_epi32_mask(any, any) == 0 {
            mask.fill(0);
        } else {
            saturated += all_channels::fix_flagged::<N, Y>(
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

/// A row's per-frame constants, as vectors.
struct Consts<const N: usize> {
    max_u16: __m256i,
    max_f: __m512,
    te_min: __m512,
    te: [__m512; N],
    /// The matrix (5 rows x 4), broadcast at each use (the loop reads them as memory operands).
    k: [[f32; 4]; 5],
}

/// The block at `i0` of the row, its lanes `lanes` (all 16 but in the row's last block):
/// merged, through the matrix and stored; its flags stored at `flags[f0..]`; returns `any`
/// ORed with them.
///
/// # Safety
/// Every lane in `lanes` is inside every row at `i0` and inside `flags` at `f0`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn block<const N: usize, const Y: bool, const C: bool>(
    c: &Consts<N>,
    rows: &[[&[u16]; N]; 4],
    outs: [*mut f32; 5],
    i0: usize,
    lanes: __mmask16,
    flags: &mut [u32],
    f0: usize,
    any: __m512i,
) -> __m512i {
    // SAFETY (whole body): the caller's contract.
    unsafe {
        let zero = _mm512_setzero_ps();
        let load = |row: &[u16]| {
            let p = row.as_ptr().add(i0);
            if lanes == !0 {
                _mm256_loadu_si256(p.cast())
            } else {
                _mm256_maskz_loadu_epi16(lanes, p.cast())
            }
        };
        let mut m = [zero; 4];
        // Per channel, the lanes whose `den` is 0 (no usable sample).
        let mut dz: [__mmask16; 4] = [0; 4];
        for ch in 0..4 {
            let mut num = zero;
            let mut den = zero;
            for (e, row) in rows[ch].iter().enumerate() {
                let raw = load(row);
                // `Kernel::sample`: the DN clamped to `max_dn`, its hat weight, the terms; the
                // first sample starts the sums, the others add with one rounding (FMA), as the
                // AVX2 kernel does.
                let raw = if C {
                    _mm256_min_epu16(raw, c.max_u16)
                } else {
                    raw
                };
                let z = _mm512_cvtepi32_ps(_mm512_cvtepu16_epi32(raw));
                let w = _mm512_min_ps(z, _mm512_sub_ps(c.max_f, z));
                if e == 0 {
                    (num, den) = (_mm512_mul_ps(z, w), _mm512_mul_ps(w, c.te[e]));
                } else {
                    num = _mm512_fmadd_ps(z, w, num);
                    den = _mm512_fmadd_ps(w, c.te[e], den);
                }
            }
            // `max(den, te_min)` as the AVX2 kernel's `vmaxps`: `den` where `den > te_min`.
            m[ch] = _mm512_div_ps(num, _mm512_max_ps(den, c.te_min));
            dz[ch] = _mm512_cmp_ps_mask::<_CMP_EQ_OQ>(den, zero);
        }
        for (e, &o) in outs.iter().enumerate().take(if Y { 5 } else { 4 }) {
            let ke = c.k[e].map(|v| _mm512_set1_ps(v));
            // `dot`'s order, ((k0 r + k1 g) + k2 b) + k3 p, each step one FMA.
            let v = _mm512_fmadd_ps(
                ke[3],
                m[3],
                _mm512_fmadd_ps(
                    ke[2],
                    m[2],
                    _mm512_fmadd_ps(ke[1], m[1], _mm512_mul_ps(ke[0], m[0])),
                ),
            );
            if lanes == !0 {
                _mm512_storeu_ps(o.add(i0), v);
            } else {
                _mm512_mask_storeu_ps(o.add(i0), lanes, v);
            }
        }
        // The flags, only in blocks with a `den == 0` lane (see the AVX2 kernel): `den == 0`
        // and some DN not 0. The missing lanes of a last block read DN 0: not flagged.
        let none = (dz[0] | dz[1] | dz[2] | dz[3]) & lanes;
        let f = if none == 0 {
            _mm512_setzero_si512()
        } else {
            let mut f = _mm512_setzero_si512();
            for (ch, (&dz, rc)) in dz.iter().zip(rows).enumerate() {
                let mut zor = _mm256_setzero_si256();
                for row in rc {
                    zor = _mm256_or_si256(zor, load(row));
                }
                let lit = _mm256_test_epi16_mask(zor, zor);
                f = _mm512_mask_or_epi32(f, dz & lit & lanes, f, _mm512_set1_epi32(1 << ch));
            }
            f
        };
        let fp = flags.as_mut_ptr().add(f0);
        if lanes == !0 {
            _mm512_storeu_si512(fp.cast(), f);
        } else {
            _mm512_mask_storeu_epi32(fp.cast(), lanes, f);
        }
        _mm512_or_si512(any, f)
    }
}
