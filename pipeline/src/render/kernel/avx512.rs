//! Pass 2's row with AVX-512 (`Isa::Avx512`): `avx2::row` with a block of [`N`] = 16 lanes
//! as one 512-bit vector.
//!
//! The same contract and the same bits as the AVX2 row (so as `avx2::block` and pass 1's
//! samples: `render/tests.rs` checks it): each block's sides are decided first, then one of
//! the 42 bodies compiled for those sides runs; saturated blocks and the row's moved-back last
//! block take a second copy of the bodies out of the loop ([`unclean`]); blocks where `s+`
//! fires run `avx2::fallback` (the AVX2 block kernel). Rows it does not take (shorter than a
//! block, modes other than `Mode::Full`, a gain exponent other than -0.5, thresholds
//! `avx2::Decide` cannot take) run the AVX2 kernel whole (`kernel::full_row`). What the 512-bit row does differently:
//! - a body is one function of 16 lanes (the AVX2 body is two `half`s of 8): every operation
//!   once per block instead of twice;
//! - comparisons give lane masks (`__mmask16`), so a select is a masked or zero-masked
//!   operation: the taper's two ANDs and blend become a zero-masked final Newton step and one
//!   masked move, the log's blend a masked multiply, the counters' ANDs masked adds;
//! - `exp2` scales by `vscalefps` (one instruction for the AVX2 code's integer subtract, add,
//!   shift and multiply) and `log2` takes the exponent and mantissa by `vgetexpps` /
//!   `vgetmantps` (for the AVX2 code's shift, two ANDs, an OR, a subtract and a conversion):
//!   the same numbers (an exact scaling; the exact exponent and mantissa of a positive normal
//!   value);
//! - the decision reduces Y and R in one vector (`Decide512::body`: the four 8-lane minima
//!   and maxima of two 128-bit-lane shuffles, then two in-lane steps: 18 instructions from
//!   Y and R to the lane mask, where the AVX2 decision on two vectors each takes 27), and
//!   indexes the AVX2 row's body tables;
//! - the saturated lanes are set by masked stores ([`masked`]).
//!
//! The reciprocal and `1 / sqrt` estimates are the AVX2 ones (`vrcpps` / `vrsqrtps` on the
//! two 256-bit halves, [`rcp_est`]): the 512-bit `vrcp14ps` / `vrsqrt14ps` are other
//! numbers, and pass 1's samples (the AVX2 block kernel, on blocks of other pixels) must be
//! the bits pass 2 computes (`render/mod.rs`; the fused pass keeps pass 2's as the next
//! analysis's). On 16 lanes the two halves cost two shuffles per estimate; `vrcp14ps` /
//! `vrsqrt14ps` instead measured no faster (`docs/perf.md`).
//!
//! Measured (`docs/perf.md`, "AVX-512 render row"): the 42 bodies are 185 instructions per
//! block on average against 375 for the AVX2 body's two halves (the bench scene's common
//! body 170 against 322, 10.6 per pixel against 20.1); the row loop's Y, decision, mask
//! test and jump 44 against 63 per block. `mesopic bench --threads 1`: the kernel row's
//! CPU time 28% less, `render_rows` 9-13% less (least of each run, a quiet window), while
//! the AVX2 code around it runs slower next to 512-bit code (the merge rows 2-10%).

use super::avx2::{self, side_of, Decide, RowPtr, Side, A, B, FALLBACK, T};
use super::{fastmath, Frame, Mode, RowAcc, RowIn, RowOut, ScaleF32, N};
use std::arch::x86_64::*;

// A block is one vector.
const _: () = assert!(N == 16);

type F = __m512;

/// What a block adds to the row's per-lane counters: kappa, and 1 per counted lane.
type Acc = (F, __m512i);

#[inline(always)]
unsafe fn sp(v: f32) -> F {
    unsafe { _mm512_set1_ps(v) }
}

/// The fixed constants of the helpers below as vectors, built once per row and hidden from
/// constant folding (as `avx2::K`: the bodies read them as memory operands).
#[derive(Clone, Copy)]
struct K {
    one: F,
    max: F,
    half: F,
    three: F,
    exp_lo: F,
    magic: F,
    exp_c: [F; 6],
    sqrt2: F,
    log_p: [F; 8],
    neg_min_pos: F,
    forty: F,
    min_pos: F,
    inf: F,
    neg_inf: F,
    log10_2: F,
    one_i: __m512i,
}

impl K {
    #[inline(always)]
    unsafe fn opaque() -> K {
        // SAFETY: plain register set-up (the caller's contract: AVX-512 F).
        std::hint::black_box(unsafe {
            K {
                one: sp(1.0),
                max: sp(f32::MAX),
                half: sp(0.5),
                three: sp(3.0),
                exp_lo: sp(-126.0),
                magic: sp(fastmath::ROUND_MAGIC),
                exp_c: fastmath::EXP2_C.map(|c| sp(c)),
                sqrt2: sp(std::f32::consts::SQRT_2),
                log_p: fastmath::LOG2_P.map(|c| sp(c)),
                neg_min_pos: sp(-f32::MIN_POSITIVE),
                forty: sp(40.0 * std::f32::consts::LOG2_E),
                min_pos: sp(f32::MIN_POSITIVE),
                inf: sp(f32::INFINITY),
                neg_inf: sp(f32::NEG_INFINITY),
                log10_2: sp(std::f32::consts::LOG10_2),
                one_i: _mm512_set1_epi32(1),
            }
        })
    }
}

/// Both 256-bit halves of `v`.
#[inline(always)]
unsafe fn halves(v: F) -> [__m256; 2] {
    unsafe { [_mm512_castps512_ps256(v), _mm512_extractf32x8_ps::<1>(v)] }
}

/// One vector of two 256-bit halves.
#[inline(always)]
unsafe fn join(lo: __m256, hi: __m256) -> F {
    unsafe { _mm512_insertf32x8::<1>(_mm512_castps256_ps512(lo), hi) }
}

/// The reciprocal estimate of `vrcpps` (AVX2's, 12 bits) on both halves: the AVX2 kernels'
/// numbers bit for bit (`vrcp14ps` gives others).
#[inline(always)]
unsafe fn rcp_est(v: F) -> F {
    unsafe {
        let [lo, hi] = halves(v);
        join(_mm256_rcp_ps(lo), _mm256_rcp_ps(hi))
    }
}

/// The `1 / sqrt` estimate of `vrsqrtps` on both halves (as [`rcp_est`]).
#[inline(always)]
unsafe fn rsqrt_est(v: F) -> F {
    unsafe {
        let [lo, hi] = halves(v);
        join(_mm256_rsqrt_ps(lo), _mm256_rsqrt_ps(hi))
    }
}

/// `1 / x`: the estimate and one Newton step (`avx2::rcp`).
#[inline(always)]
unsafe fn rcp(k: &K, v: F) -> F {
    unsafe {
        let r = rcp_est(v);
        let e = _mm512_fnmadd_ps(v, r, k.one);
        _mm512_fmadd_ps(r, e, r)
    }
}

/// [`rcp`] where `keep` is set, 0 elsewhere (the Newton step zero-masked).
#[inline(always)]
unsafe fn rcp_z(k: &K, keep: __mmask16, v: F) -> F {
    unsafe {
        let r = rcp_est(v);
        let e = _mm512_fnmadd_ps(v, r, k.one);
        _mm512_maskz_fmadd_ps(keep, r, e, r)
    }
}

/// `2 / sqrt(x)` (`avx2::rsqrt2`).
#[inline(always)]
unsafe fn rsqrt2(k: &K, x: F) -> F {
    unsafe {
        let v = _mm512_min_ps(x, k.max);
        let y = rsqrt_est(v);
        let t = _mm512_fnmadd_ps(_mm512_mul_ps(v, y), y, k.three);
        _mm512_mul_ps(y, t)
    }
}

/// `avx2::exp2_below` (`x` at most 127): the power of two applied by `vscalefps`, which
/// multiplies by `2^n` exactly as the AVX2 code's product with the float built from `n`'s
/// bits (`n` is at least -126, so that float is normal; one rounding either way).
#[inline(always)]
unsafe fn exp2_below(k: &K, x: F) -> F {
    unsafe {
        // max returns its second operand on NaN: NaN counts as -126.
        let x = _mm512_max_ps(x, k.exp_lo);
        let big = _mm512_add_ps(x, k.magic);
        let n = _mm512_sub_ps(big, k.magic);
        let f = _mm512_sub_ps(x, n);
        let mut p = k.exp_c[5];
        for j in (0..5).rev() {
            p = _mm512_fmadd_ps(p, f, k.exp_c[j]);
        }
        _mm512_scalef_ps(p, n)
    }
}

/// `avx2::log2` (positive normal inputs; +inf gives +inf, where the AVX2 code gives 128:
/// the callers mask both): the exponent by `vgetexpps` (the unbiased exponent as a float, as
/// the AVX2 code's integer converted) and the mantissa in [1, 2) by `vgetmantps` (the same
/// bits as its masks).
#[inline(always)]
unsafe fn log2(k: &K, x: F) -> F {
    unsafe {
        let m = _mm512_getmant_ps::<_MM_MANT_NORM_1_2, _MM_MANT_SIGN_SRC>(x);
        let e = _mm512_getexp_ps(x);
        let big = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(m, k.sqrt2);
        let m = _mm512_mask_mul_ps(m, big, k.half, m);
        // Exact: a small integer plus one.
        let e = _mm512_mask_add_ps(e, big, e, k.one);
        let t = _mm512_sub_ps(m, k.one);
        let mut p = k.log_p[7];
        for j in (0..7).rev() {
            p = _mm512_fmadd_ps(p, t, k.log_p[j]);
        }
        _mm512_fmadd_ps(t, p, e)
    }
}

/// One `s-` taper's thresholds and weight as vectors (`avx2::Taper`).
#[derive(Clone, Copy)]
struct Taper {
    t0: F,
    t1: F,
    /// `w log2(e)`.
    wl: F,
}

impl Taper {
    #[inline(always)]
    unsafe fn of(s: &ScaleF32) -> Taper {
        unsafe {
            Taper {
                t0: sp(s.t0),
                t1: sp(s.t1),
                wl: sp(s.w * std::f32::consts::LOG2_E),
            }
        }
    }
}

/// `s-` of a block on `side` (`avx2::minus_t`): the lanes outside `(t0, t1)` and those whose
/// exponent reaches the cap by the zero-masked Newton step and one masked move.
#[inline(always)]
unsafe fn minus_t(k: &K, s: &Taper, side: Side, x: F) -> F {
    unsafe {
        match side {
            Side::Below => return _mm512_setzero_ps(),
            Side::Above => return k.one,
            Side::Taper => {}
        }
        let a = _mm512_sub_ps(x, s.t0);
        let b = _mm512_sub_ps(x, s.t1);
        let q = _mm512_mul_ps(s.wl, _mm512_add_ps(a, b));
        // min returns its second operand on NaN: -MIN_POSITIVE, as the select.
        let d = rcp(k, _mm512_min_ps(_mm512_mul_ps(a, b), k.neg_min_pos));
        let z = _mm512_mul_ps(q, d);
        let zc = _mm512_min_ps(z, k.forty);
        // Above t0 (NaN is not) and below the cap.
        let inside = _mm512_mask_cmp_ps_mask::<_CMP_LT_OQ>(
            _mm512_cmp_ps_mask::<_CMP_GT_OQ>(x, s.t0),
            z,
            k.forty,
        );
        let v = rcp_z(k, inside, _mm512_add_ps(exp2_below(k, zc), k.one));
        _mm512_mask_mov_ps(v, _mm512_cmp_ps_mask::<_CMP_GE_OQ>(x, s.t1), k.one)
    }
}

/// `v s` for `s` an `s-` of a block on `side` (exactly `v` where `s` is 1).
#[inline(always)]
unsafe fn times(v: F, s: F, side: Side) -> F {
    unsafe {
        if side == Side::Above {
            v
        } else {
            _mm512_mul_ps(v, s)
        }
    }
}

/// `v s + acc` for `s` an `s-` of a block on `side` (`avx2::times_add`).
#[inline(always)]
unsafe fn times_add(v: F, s: F, side: Side, acc: F) -> F {
    unsafe {
        match side {
            Side::Above => _mm512_add_ps(acc, v),
            Side::Below => acc,
            Side::Taper => _mm512_fmadd_ps(v, s, acc),
        }
    }
}

/// Twice Eq. 27's `p_c` (`avx2::gain`).
#[inline(always)]
unsafe fn gain(k: &K, f: &Frame, c: &[F; 3], reff: F) -> [F; 3] {
    unsafe {
        let mut p = [_mm512_setzero_ps(); 3];
        for ch in 0..3 {
            let b = _mm512_fmadd_ps(sp(f.ga), c[ch], k.one);
            p[ch] = rsqrt2(k, _mm512_fmadd_ps(sp(f.gk[ch]), reff, b));
        }
        p
    }
}

/// `r_eff p` per cone class (`avx2::times_reff`).
#[inline(always)]
unsafe fn times_reff(p: &[F; 3], reff: F) -> [F; 3] {
    unsafe {
        [
            _mm512_mul_ps(reff, p[0]),
            _mm512_mul_ps(reff, p[1]),
            _mm512_mul_ps(reff, p[2]),
        ]
    }
}

/// The rod terms' inputs `s r_eff p` (`avx2::rods_in`).
#[inline(always)]
unsafe fn rods_in(p: &[F; 3], reff: F, rp: &[F; 3], s: F, side: Side) -> [F; 3] {
    unsafe {
        if side == Side::Taper {
            times_reff(p, _mm512_mul_ps(s, reff))
        } else {
            *rp
        }
    }
}

/// `acc + w . srp` as three multiply-adds (`avx2::rods_add`).
#[inline(always)]
unsafe fn rods_add(w: &[f32; 3], srp: &[F; 3], acc: F) -> F {
    unsafe {
        let a = _mm512_fmadd_ps(sp(w[0]), srp[0], acc);
        let a = _mm512_fmadd_ps(sp(w[1]), srp[1], a);
        _mm512_fmadd_ps(sp(w[2]), srp[2], a)
    }
}

/// `w . (l, m, s)` (`avx2::dot3`).
#[inline(always)]
unsafe fn dot3(w: &[f32; 3], l: F, m: F, s: F) -> F {
    unsafe {
        _mm512_fmadd_ps(
            sp(w[2]),
            s,
            _mm512_fmadd_ps(sp(w[1]), m, _mm512_mul_ps(sp(w[0]), l)),
        )
    }
}

/// `avx2::Decide` on one vector: the thresholds and body tables are the AVX2 row's; the
/// block's least and largest Y and R come from one reduction of 16-lane vectors.
struct Decide512 {
    /// The lanes of the reduced vector each threshold is compared with.
    pick: __m512i,
    /// The AVX2 decision's seven thresholds, NaN in the lanes above (never set).
    thr: F,
    sign: F,
    table: &'static [u8; 256],
}

impl Decide512 {
    /// `avx2::Decide::new` (`None` where the row is not taken).
    #[inline(always)]
    unsafe fn new(f: &Frame) -> Option<Decide512> {
        // SAFETY: register set-up and stores to local arrays (the caller's contract).
        unsafe {
            let d = Decide::new(f)?;
            let mut thr = [f32::NAN; N];
            _mm256_storeu_ps(thr.as_mut_ptr(), d.thr);
            let mut pick8 = [0i32; 8];
            _mm256_storeu_si256(pick8.as_mut_ptr() as *mut __m256i, d.pick);
            // The AVX2 decision's reduced lanes `[max Y, -min Y, max R, -min R]` are lanes
            // 0, 8, 4 and 12 of `body`'s (each 128-bit lane holds one, in all four places).
            let mut pick = [0i32; N];
            for i in 0..8 {
                pick[i] = [0, 8, 4, 12][(pick8[i] & 3) as usize];
            }
            Some(Decide512 {
                pick: _mm512_loadu_si512(pick.as_ptr() as *const _),
                thr: _mm512_loadu_ps(thr.as_ptr()),
                sign: sp(-0.0),
                table: d.table,
            })
        }
    }

    /// The body index of the block of Y `y` and R `r` (the sides of `avx2::Decide::body`).
    #[inline(always)]
    unsafe fn body(&self, y: F, r: F) -> u8 {
        unsafe {
            let zero = _mm512_setzero_ps();
            // max returns its second operand on NaN: NaN to 0.
            let (y, r) = (_mm512_max_ps(y, zero), _mm512_max_ps(r, zero));
            // 128-bit lanes [y0, y1, r0, r1] (0x44) and [y2, y3, r2, r3] (0xee): their
            // maxima and negated minima are 8 of Y and 8 of R each.
            let p = _mm512_shuffle_f32x4::<0x44>(y, r);
            let q = _mm512_shuffle_f32x4::<0xee>(y, r);
            let mx = _mm512_max_ps(p, q);
            let mn = _mm512_xor_ps(_mm512_min_ps(p, q), self.sign);
            // Lanes [max Y, max R, -min Y, -min R] of four values each (lanes 0, 2 of both
            // by 0x88, lanes 1, 3 by 0xdd); then within each lane: its 64-bit halves
            // swapped (0x4e), its pairs swapped (0xb1).
            let v = _mm512_max_ps(
                _mm512_shuffle_f32x4::<0x88>(mx, mn),
                _mm512_shuffle_f32x4::<0xdd>(mx, mn),
            );
            let v = _mm512_max_ps(v, _mm512_permute_ps::<0x4e>(v));
            let v = _mm512_max_ps(v, _mm512_permute_ps::<0xb1>(v));
            let lanes = _mm512_permutexvar_ps(self.pick, v);
            let m = _mm512_cmp_ps_mask::<_CMP_GE_OQ>(lanes, self.thr);
            // (The lanes above 7 compare with NaN: the mask fits the 256-entry table.)
            self.table[m as u8 as usize]
        }
    }
}

/// Pass 2's kernel on one row with AVX-512 (see the module docs): the row's counters as
/// `kernel::full_row_simd` sums them, or `None` (nothing done) for rows the AVX2 kernel
/// must take (shorter than a block, modes other than `Mode::Full`, an exponent other than
/// -0.5, thresholds `avx2::Decide` cannot take).
///
/// # Safety
/// The CPU must have AVX-512 F, BW, DQ and VL, AVX2 and FMA.
#[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx2,fma")]
pub(super) unsafe fn full_row(f: &Frame, inp: &RowIn<'_>, out: &mut RowOut<'_>) -> Option<RowAcc> {
    let w = inp.mask.len();
    let [l, m, s, r, y] = inp.lmsry;
    let fits = [l, m, s, r].iter().all(|p| p.len() >= w)
        && (inp.yw.is_some() || y.len() >= w)
        && out.rgb.iter().all(|p| p.len() >= w)
        && out.lum.len() >= w
        && out.log.len() >= w
        && out.post.len() >= w;
    if f.mode != Mode::Full || !f.sqrt || !fits || w < N {
        return None;
    }
    // SAFETY: the caller's contract.
    let dec = unsafe { Decide512::new(f) }?;
    // The current rendering of the `NOW` bodies (the goal stands in for the others).
    let n = f.now.as_ref().unwrap_or(&f.goal);
    // SAFETY (whole block): every access is at x..x + N <= w of rows at least w long; the
    // intrinsics need the caller's features.
    unsafe {
        let p = RowPtr {
            l: l.as_ptr(),
            m: m.as_ptr(),
            s: s.as_ptr(),
            r: r.as_ptr(),
            y: if inp.yw.is_some() {
                std::ptr::null()
            } else {
                y.as_ptr()
            },
            yw: inp.yw.unwrap_or([0.0; 2]),
            mask: inp.mask.as_ptr(),
            rgb: [
                out.rgb[0].as_mut_ptr(),
                out.rgb[1].as_mut_ptr(),
                out.rgb[2].as_mut_ptr(),
            ],
            lum: out.lum.as_mut_ptr(),
            log: out.log.as_mut_ptr(),
            post: out.post.as_mut_ptr(),
            // (The AVX2 tapers: read by nothing here, `avx2::fallback` takes the frame's.)
            tapers: [avx2::Taper::of(&f.goal.cones); 4],
        };
        let t = &std::hint::black_box([
            Taper::of(&f.goal.cones),
            Taper::of(&f.goal.rods),
            Taper::of(&n.cones),
            Taper::of(&n.rods),
        ]);
        let k = &K::opaque();
        let mut acc: Acc = (_mm512_setzero_ps(), _mm512_setzero_si512());
        // Whole blocks, then the last one moved back to end at w (`avx2::row`).
        let full = w - w % N;
        let mut x = 0;
        while x < full {
            let (y, i, mb) = prepare(&dec, &p, x);
            if _mm_testz_si128(mb, mb) != 0 {
                dispatch(k, f, &p, t, x, y, i, &mut acc);
            } else {
                let (kap, cnt) = unclean(k, f, &p, t, x, y, i, mb, 0);
                acc = (_mm512_add_ps(acc.0, kap), _mm512_add_epi32(acc.1, cnt));
            }
            x += N;
        }
        if full < w {
            let x = w - N;
            let (y, i, mb) = prepare(&dec, &p, x);
            let (kap, cnt) = unclean(k, f, &p, t, x, y, i, mb, full - x);
            acc = (_mm512_add_ps(acc.0, kap), _mm512_add_epi32(acc.1, cnt));
        }
        let mut kappa = [0.0f32; N];
        let mut visible = [0u32; N];
        _mm512_storeu_ps(kappa.as_mut_ptr(), acc.0);
        _mm512_storeu_si512(visible.as_mut_ptr() as *mut _, acc.1);
        // As `full_row_simd` sums its lanes (the same per-lane sums: the same row acc).
        let mut ra = RowAcc::default();
        for i in 0..N {
            ra.visible += u64::from(visible[i]);
            ra.kappa_sum += f64::from(kappa[i]);
        }
        Some(ra)
    }
}

/// The Y of the block at `x` (read, or from L and M), its body index and its saturation
/// mask bytes (`avx2::prepare`).
#[inline(always)]
unsafe fn prepare(dec: &Decide512, p: &RowPtr, x: usize) -> (F, u8, __m128i) {
    // SAFETY: as in `full_row` (x + N <= w).
    unsafe {
        let r = _mm512_loadu_ps(p.r.add(x));
        let y = if p.y.is_null() {
            // The AVX2 row's products and sum (not fused): the Y plane's bits.
            _mm512_add_ps(
                _mm512_mul_ps(sp(p.yw[0]), _mm512_loadu_ps(p.l.add(x))),
                _mm512_mul_ps(sp(p.yw[1]), _mm512_loadu_ps(p.m.add(x))),
            )
        } else {
            _mm512_loadu_ps(p.y.add(x))
        };
        let i = dec.body(y, r);
        (y, i, _mm_loadu_si128(p.mask.add(x) as *const __m128i))
    }
}

/// A block with a saturated pixel or lanes a block before it counted (the row's last,
/// moved back by `skip` lanes): `avx2::unclean` (its body adds to zeroed counters, the
/// saturated lanes set by [`masked`], the new lanes' counters returned).
#[inline(never)]
#[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn unclean(
    k: &K,
    f: &Frame,
    p: &RowPtr,
    t: &[Taper; 4],
    x: usize,
    y: F,
    i: u8,
    mb: __m128i,
    skip: usize,
) -> Acc {
    // SAFETY: as in `full_row`.
    unsafe {
        let mut part: Acc = (_mm512_setzero_ps(), _mm512_setzero_si512());
        dispatch(k, f, p, t, x, y, i, &mut part);
        let (kap, cnt) = masked(k, p, x, mb, part);
        // skip < N: the lanes from `skip` on.
        let new = (0xffff_u32 << skip) as __mmask16;
        (
            _mm512_maskz_mov_ps(new, kap),
            _mm512_maskz_mov_epi32(new, cnt),
        )
    }
}

/// The saturated lanes (mask bytes `mb`) of a block a body stored: lum, RGB and post 0, log
/// `-inf`, not counted (`avx2::masked`), by masked stores.
#[inline(always)]
unsafe fn masked(k: &K, p: &RowPtr, x: usize, mb: __m128i, acc: Acc) -> Acc {
    unsafe {
        let sat = _mm_test_epi8_mask(mb, mb);
        if sat == 0 {
            return acc;
        }
        let zero = _mm512_setzero_ps();
        for q in [p.lum, p.rgb[0], p.rgb[1], p.rgb[2], p.post] {
            _mm512_mask_storeu_ps(q.add(x), sat, zero);
        }
        _mm512_mask_storeu_ps(p.log.add(x), sat, k.neg_inf);
        (
            _mm512_maskz_mov_ps(!sat, acc.0),
            _mm512_maskz_mov_epi32(!sat, acc.1),
        )
    }
}

/// The body of index `i` (`avx2::body_index`; 0..42) on the block at `x`: one jump table;
/// [`FALLBACK`] runs `avx2::fallback`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn dispatch(
    k: &K,
    f: &Frame,
    p: &RowPtr,
    t: &[Taper; 4],
    x: usize,
    y: F,
    i: u8,
    acc: &mut Acc,
) {
    unsafe {
        if i > FALLBACK {
            // SAFETY: the AVX2 row's body tables hold 0..=FALLBACK only (asserted when
            // compiling, next to them).
            std::hint::unreachable_unchecked();
        }
        match i {
            0 => body::<A, B, false, A, A>(k, f, p, t, x, y, acc),
            1 => body::<A, B, true, A, B>(k, f, p, t, x, y, acc),
            2 => body::<A, B, true, A, A>(k, f, p, t, x, y, acc),
            3 => body::<A, B, true, A, T>(k, f, p, t, x, y, acc),
            4 => body::<A, B, true, T, B>(k, f, p, t, x, y, acc),
            5 => body::<A, B, true, T, A>(k, f, p, t, x, y, acc),
            6 => body::<A, B, true, T, T>(k, f, p, t, x, y, acc),
            7 => body::<A, A, false, A, A>(k, f, p, t, x, y, acc),
            8 => body::<A, A, true, A, B>(k, f, p, t, x, y, acc),
            9 => body::<A, A, true, A, A>(k, f, p, t, x, y, acc),
            10 => body::<A, A, true, A, T>(k, f, p, t, x, y, acc),
            11 => body::<A, A, true, T, B>(k, f, p, t, x, y, acc),
            12 => body::<A, A, true, T, A>(k, f, p, t, x, y, acc),
            13 => body::<A, A, true, T, T>(k, f, p, t, x, y, acc),
            14 => body::<A, T, false, A, A>(k, f, p, t, x, y, acc),
            15 => body::<A, T, true, A, B>(k, f, p, t, x, y, acc),
            16 => body::<A, T, true, A, A>(k, f, p, t, x, y, acc),
            17 => body::<A, T, true, A, T>(k, f, p, t, x, y, acc),
            18 => body::<A, T, true, T, B>(k, f, p, t, x, y, acc),
            19 => body::<A, T, true, T, A>(k, f, p, t, x, y, acc),
            20 => body::<A, T, true, T, T>(k, f, p, t, x, y, acc),
            21 => body::<T, B, false, A, A>(k, f, p, t, x, y, acc),
            22 => body::<T, B, true, A, B>(k, f, p, t, x, y, acc),
            23 => body::<T, B, true, A, A>(k, f, p, t, x, y, acc),
            24 => body::<T, B, true, A, T>(k, f, p, t, x, y, acc),
            25 => body::<T, B, true, T, B>(k, f, p, t, x, y, acc),
            26 => body::<T, B, true, T, A>(k, f, p, t, x, y, acc),
            27 => body::<T, B, true, T, T>(k, f, p, t, x, y, acc),
            28 => body::<T, A, false, A, A>(k, f, p, t, x, y, acc),
            29 => body::<T, A, true, A, B>(k, f, p, t, x, y, acc),
            30 => body::<T, A, true, A, A>(k, f, p, t, x, y, acc),
            31 => body::<T, A, true, A, T>(k, f, p, t, x, y, acc),
            32 => body::<T, A, true, T, B>(k, f, p, t, x, y, acc),
            33 => body::<T, A, true, T, A>(k, f, p, t, x, y, acc),
            34 => body::<T, A, true, T, T>(k, f, p, t, x, y, acc),
            35 => body::<T, T, false, A, A>(k, f, p, t, x, y, acc),
            36 => body::<T, T, true, A, B>(k, f, p, t, x, y, acc),
            37 => body::<T, T, true, A, A>(k, f, p, t, x, y, acc),
            38 => body::<T, T, true, A, T>(k, f, p, t, x, y, acc),
            39 => body::<T, T, true, T, B>(k, f, p, t, x, y, acc),
            40 => body::<T, T, true, T, A>(k, f, p, t, x, y, acc),
            41 => body::<T, T, true, T, T>(k, f, p, t, x, y, acc),
            _ => {
                let [lo, hi] = halves(y);
                let (kap, cnt) = avx2::fallback(f, p, x, [lo, hi]);
                // Its counts are -1 per counted lane.
                let cnt = _mm512_inserti64x4::<1>(_mm512_castsi256_si512(cnt[0]), cnt[1]);
                acc.0 = _mm512_add_ps(acc.0, join(kap[0], kap[1]));
                acc.1 = _mm512_sub_epi32(acc.1, cnt);
            }
        }
    }
}

/// One block of the row with its sides fixed (`avx2::body`, the two `half`s as one vector):
/// goal cones `GC`, goal rods `GR`, and with `NOW` the current rendering's `NC`, `NR`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn body<const GC: u8, const GR: u8, const NOW: bool, const NC: u8, const NR: u8>(
    k: &K,
    f: &Frame,
    p: &RowPtr,
    t: &[Taper; 4],
    x: usize,
    y: F,
    acc: &mut Acc,
) {
    let (gc, gr, nc, nr) = (side_of(GC), side_of(GR), side_of(NC), side_of(NR));
    // SAFETY: as in `full_row`.
    unsafe {
        let zero = _mm512_setzero_ps();
        let (l, m, s, r) = (
            _mm512_loadu_ps(p.l.add(x)),
            _mm512_loadu_ps(p.m.add(x)),
            _mm512_loadu_ps(p.s.add(x)),
            _mm512_loadu_ps(p.r.add(x)),
        );
        // max returns its second operand on NaN: pos() of the generic code.
        let c = [
            _mm512_max_ps(l, zero),
            _mm512_max_ps(m, zero),
            _mm512_max_ps(s, zero),
        ];
        let rr = _mm512_max_ps(r, zero);
        let den = _mm512_min_ps(_mm512_fmadd_ps(rr, sp(f.inv_h), k.one), k.max);
        let reff = _mm512_mul_ps(rr, rcp(k, den));
        let ycc = dot3(&f.cones.y, l, m, s);
        let smc = minus_t(k, &t[0], gc, y);
        let smr = minus_t(k, &t[1], gr, r);
        // The gain control once, where some rendering's rods see something.
        let (pg, rp, rl) = if GR != B || (NOW && NR != B) {
            let pg = gain(k, f, &c, reff);
            let rp = times_reff(&pg, reff);
            let rl = dot3(&f.klh, rp[0], rp[1], rp[2]);
            (pg, rp, rl)
        } else {
            ([zero; 3], [zero; 3], zero)
        };
        // (Saturated lanes are set afterwards: see `masked`.)
        let lum = times_add(rl, smr, gr, times(ycc, smc, gc));
        _mm512_storeu_ps(p.lum.add(x), lum);
        let valid = _mm512_mask_cmp_ps_mask::<_CMP_LT_OQ>(
            _mm512_cmp_ps_mask::<_CMP_GE_OQ>(lum, k.min_pos),
            lum,
            k.inf,
        );
        let lg = log2(k, _mm512_max_ps(lum, k.min_pos));
        _mm512_storeu_ps(
            p.log.add(x),
            _mm512_mask_mul_ps(k.neg_inf, valid, lg, k.log10_2),
        );
        let (cm, km) = (&f.cones.m, &f.kh);
        let srp = rods_in(&pg, reff, &rp, smr, gr);
        for ch in 0..3 {
            let mut o = times(dot3(&cm[ch], l, m, s), smc, gc);
            if GR != B {
                o = rods_add(&km[ch], &srp, o);
            }
            _mm512_storeu_ps(p.rgb[ch].add(x), o);
        }
        let visible = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(lum, zero);
        // log > -inf exactly where valid (lg is finite there).
        let counted = valid;
        if NOW {
            let smc_t = minus_t(k, &t[2], nc, y);
            let smr_t = minus_t(k, &t[3], nr, r);
            let lum_t = times_add(rl, smr_t, nr, times(ycc, smc_t, nc));
            let num = _mm512_max_ps(lum_t, zero);
            let inv = rcp(k, _mm512_max_ps(lum, k.min_pos));
            let post = _mm512_maskz_mul_ps(visible, num, inv);
            _mm512_storeu_ps(p.post.add(x), post);
            acc.0 = _mm512_mask_add_ps(acc.0, counted, acc.0, post);
        } else {
            _mm512_storeu_ps(p.post.add(x), _mm512_maskz_mov_ps(visible, k.one));
            acc.0 = _mm512_mask_add_ps(acc.0, counted, acc.0, k.one);
        }
        acc.1 = _mm512_mask_add_epi32(acc.1, counted, acc.1, k.one_i);
    }
}

/// Whether [`full_row`] takes a row whole (for the tests: that they reach the 512-bit row).
///
/// # Safety
/// As [`full_row`].
#[cfg(test)]
pub(crate) unsafe fn takes(f: &Frame, inp: &RowIn<'_>, out: &mut RowOut<'_>) -> bool {
    // SAFETY: the caller's contract.
    unsafe { full_row(f, inp, out) }.is_some()
}
