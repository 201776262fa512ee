//! The vector per-pixel passes of the renderer: Algorithm 1 and the video rule on blocks of
//! [`N`] pixels in structure-of-arrays form, and the final gain / gamut / encode step, each
//! compiled for AVX2, SSE4.1 and NEON by [`multiversion!`] and chosen by [`Isa`] at run time.
//!
//! The per-pixel references are [`super::brightness::Kernel`] (Algorithm 1, kappa) and
//! [`super::encode::Encoder::encode`] with [`gamut_map`] (the final step): `Isa::Scalar` runs
//! them, and the tests in `render/tests.rs` check every vector kernel against them on random
//! inputs.
//!
//! What makes the vector kernels fast (and equal to the references up to f32 rounding):
//! - every per-frame constant is folded once per frame into a [`Frame`]: the pupil area and
//!   the troland factors into the gain-control terms, the Purkinje opponent algebra (Eq. 28-32)
//!   and the rod display matrix into one 3x3 matrix on the three gain-control values, the rod
//!   saturation into one reciprocal;
//! - the lane loops are branch-free (selects compile to blends), with
//!   [`fastmath`] instead of libm (`exp2` by magic-number rounding and a degree-5 polynomial,
//!   `log2` by a division-free degree-8 polynomial on the mantissa, fused multiply-adds in the
//!   AVX2 and NEON copies); every reciprocal (`s-`'s two, the rod saturation, `post`) and the
//!   Purkinje gain control's `1 / sqrt` by the hardware estimates and a Newton step
//!   (`simd::Ops`) instead of the divider;
//! - the final step maps a row into planar linear rows, then encodes them with one table
//!   gather per 8 values ([`super::encode`], AVX2) and a byte shuffle into interleaved RGB;
//! - per block of 16 pixels, one test skips work no lane needs: `s-` when every lane is above
//!   `t1` (1) or at/below `t0` (0), `s+` when no lane reaches `t2`, the Purkinje gain control
//!   and the rod term when no lane's rods are above `t0`. The skipped lanes get exactly the
//!   values the full computation gives;
//! - the AVX2 copies run `avx2::block`, the same arithmetic written with intrinsics 8 lanes
//!   (one vector) at a time after the block's skips are decided (default gain exponent; the
//!   generic block otherwise): the generic block's 16-lane arrays did not fit the 16 vector
//!   registers and LLVM's SLP vectoriser split many lane loops into odd-width pieces (78 ->
//!   58 instructions per pixel in `mesopic bench`). Its dot products and `s-`-weighted sums
//!   are fused multiply-adds, and a weight that the block's side makes exactly 1 is not
//!   multiplied.

// Lane loops index several fixed-size arrays by the lane (reads clearer than zips of five
// iterators, and vectorises the same); comparisons are written negated on purpose where NaN
// must land on one side.
#![allow(clippy::needless_range_loop, clippy::neg_cmp_op_on_partial_ord)]

use super::brightness::{Kernel, Mode, PurkinjeF32, Rendering, ScaleF32};
use super::display::PixelMatrix;
use super::fastmath;
use super::simd::{multiversion, multiversion_ops, Ops};
use crate::isa::Isa;

/// Pixels per block. Why 16: two AVX2 vectors (four SSE/NEON vectors) per operation, enough
/// to hide latencies, and the block-level skips stay likely to apply (16 neighbouring pixels
/// of one row usually share their side of a threshold).
pub(crate) const N: usize = 16;

/// One rendering's constants in the form the block code uses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Rend {
    pub(crate) cones: ScaleF32,
    pub(crate) rods: ScaleF32,
    /// `0.33 A` (gain times pupil area): the cone trolands' share of Eq. 27's bracket.
    ga: f32,
    /// `0.33 kappa_c A`: the rod trolands' share, per cone class.
    gk: [f32; 3],
    /// Rod display RGB per unit of `r_eff` as a linear map of `p_c = bracket_c^-0.5`
    /// (Eq. 27's `1 / m_c`, the opponent rows Eq. 29-31, the inverse Eq. 32 and the rod
    /// display matrix multiplied together).
    k: [[f32; 3]; 3],
    /// The luminance row of `k`.
    kl: [f32; 3],
}

impl Rend {
    fn new(r: &Rendering, rods: &PixelMatrix) -> Rend {
        let p: &PurkinjeF32 = &r.purkinje;
        // The shift per unit r_eff for p = e_j (linear in p): Eq. 27's 1/m_c, 29-32.
        let t: [[f64; 3]; 3] = std::array::from_fn(|j| {
            let mut g = [0.0f64; 3];
            g[j] = f64::from(p.inv_m[j]);
            let alpha = f64::from(p.alpha);
            let lum = alpha * g[0] + (1.0 - alpha) * g[1];
            let rho = p.rho.map(f64::from);
            let o1 = f64::from(p.xk1) * (rho[0] * g[1] - rho[1] * g[0]);
            let o2 = f64::from(p.y) * (rho[2] * g[2] - f64::from(p.k1) * rho[3] * lum);
            let o3 = f64::from(p.z) * lum;
            [0.5 * (o3 - o1), 0.5 * (o1 + o3), o2 + o3]
        });
        let k: [[f32; 3]; 3] = std::array::from_fn(|i| {
            std::array::from_fn(|j| {
                (0..3)
                    .map(|c| f64::from(rods.m[i][c]) * t[j][c])
                    .sum::<f64>() as f32
            })
        });
        let kl: [f32; 3] = std::array::from_fn(|j| {
            (0..3).map(|c| f64::from(rods.y[c]) * t[j][c]).sum::<f64>() as f32
        });
        let ga = f64::from(p.gain) * f64::from(p.area);
        Rend {
            cones: r.cones,
            rods: r.rods,
            ga: ga as f32,
            gk: p.kappa.map(|k| (ga * f64::from(k)) as f32),
            k,
            kl,
        }
    }
}

/// Everything the block kernel needs for one frame (built once per frame from [`Kernel`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Frame {
    mode: Mode,
    cones: PixelMatrix,
    /// `1 / half_saturation` of the rod saturation (0 without saturation): `r_eff = R / (1 +
    /// R / h)`, the same as `R h / (h + R)`.
    inv_h: f32,
    /// Eq. 27's exponent, and whether it is the default -0.5 (then `rsqrt`).
    exponent: f32,
    sqrt: bool,
    goal: Rend,
    now: Option<Rend>,
    /// Whether the two renderings have the same gain control (equal pupils: a fixed pupil,
    /// or the same cone threshold): the current rendering then reuses the goal's `p_c`.
    share_gain: bool,
}

impl Frame {
    pub(crate) fn new(k: &Kernel) -> Frame {
        let p = &k.goal.purkinje;
        let goal = Rend::new(&k.goal, &k.rods);
        let now = k.now.as_ref().map(|r| Rend::new(r, &k.rods));
        let share_gain = now.is_some_and(|n| n.ga == goal.ga && n.gk == goal.gk && n.kl == goal.kl);
        Frame {
            mode: k.mode,
            cones: k.cones,
            inv_h: p.half_saturation.map_or(0.0, |h| 1.0 / h),
            exponent: p.exponent,
            sqrt: p.sqrt_path,
            goal,
            now,
            share_gain,
        }
    }

    /// Whether the current rendering reuses the goal's gain control.
    #[cfg(test)]
    pub(crate) fn shares_gain(&self) -> bool {
        self.share_gain
    }
}

/// `max(v, 0)` with NaN to 0, as one vector max.
#[inline(always)]
fn pos(v: f32) -> f32 {
    if v > 0.0 {
        v
    } else {
        0.0
    }
}

/// `s+` (model.md's reading of Eq. 22).
#[inline(always)]
fn plus_lane<O: Ops>(s: &ScaleF32, x: f32) -> f32 {
    let xm = if x > s.t2 { x } else { s.t2 };
    let u = xm * s.inv_t2;
    let v = (1.0 + fastmath::powf_with::<O>(u - 1.0 + s.c, s.alpha1) - s.c_pow) / u;
    if x >= s.t2 {
        v
    } else {
        1.0
    }
}

/// `s-` (Eq. 21) of a block: `z = w (a + b) / (a b)` with `a = x - t0`, `b = x - t1` (the two
/// fractions of the exponent over one denominator) and `1 / (e^z + 1)`, both reciprocals by
/// [`Ops::rcp`]. Skipped (exact 1 or 0) when every lane is above `t1` or at/below `t0`.
/// Returns false when every lane is 0 by the second skip.
#[inline(always)]
fn minus_block<O: Ops>(s: &ScaleF32, x: &[f32; N], out: &mut [f32; N]) -> bool {
    // Boolean reductions (no counters: the test profile's overflow checks would keep a
    // counter from vectorising).
    let (mut all_hi, mut all_lo) = (true, true);
    for &v in x {
        all_hi &= v >= s.t1;
        all_lo &= !(v > s.t0);
    }
    if all_hi {
        *out = [1.0; N];
        return true;
    }
    if all_lo {
        *out = [0.0; N];
        return false;
    }
    let mut q = [0.0f32; N];
    let mut d = [0.0f32; N];
    for i in 0..N {
        // Lanes outside (t0, t1) are evaluated where they are and replaced below: each step
        // keeps them finite or sends them to a clamp (a b >= 0 there, so the reciprocal is
        // of -MIN_POSITIVE; z = NaN or above 40 is held at 40, -inf at exp2's -126). No
        // select of the argument: its lane masks made LLVM pack and unpack bool vectors.
        let xi = x[i];
        let (a, b) = (xi - s.t0, xi - s.t1);
        q[i] = s.w * (a + b);
        // a > 0 > b: the product is negative; kept at least one normal away from 0 so that
        // its reciprocal is finite.
        let ab = a * b;
        d[i] = if ab < -f32::MIN_POSITIVE {
            ab
        } else {
            -f32::MIN_POSITIVE
        };
    }
    O::rcp(&mut d);
    let mut e = [0.0f32; N];
    for i in 0..N {
        let z = q[i] * d[i];
        q[i] = z;
        // Above 40 the taper is below 4e-18: 0, so no subnormal reaches the products
        // downstream.
        let zc = if z < 40.0 { z } else { 40.0 };
        e[i] = fastmath::exp_with::<O>(zc) + 1.0;
    }
    O::rcp(&mut e);
    for i in 0..N {
        // One float select per condition (at/above t1 is taken by the last).
        let v = if q[i] < 40.0 { e[i] } else { 0.0 };
        let v = if x[i] > s.t0 { v } else { 0.0 };
        out[i] = if x[i] >= s.t1 { 1.0 } else { v };
    }
    true
}

/// `s+` of a block; false when no lane reaches `t2` (all 1).
#[inline(always)]
fn plus_block<O: Ops>(s: &ScaleF32, x: &[f32; N], out: &mut [f32; N]) -> bool {
    let mut any = false;
    for &v in x {
        any |= v >= s.t2;
    }
    if !any {
        *out = [1.0; N];
    } else {
        for i in 0..N {
            out[i] = plus_lane::<O>(s, x[i]);
        }
    }
    any
}

/// One block's inputs.
pub(crate) struct BlockIn<'a> {
    pub(crate) l: &'a [f32; N],
    pub(crate) m: &'a [f32; N],
    pub(crate) s: &'a [f32; N],
    pub(crate) r: &'a [f32; N],
    pub(crate) y: &'a [f32; N],
    pub(crate) mask: &'a [u8; N],
}

/// One block's outputs (see [`super::brightness::PixelOut`]; `log` is `log10(lum)` or `-inf`
/// where the pixel takes no part in the statistics).
pub(crate) struct BlockOut {
    pub(crate) rgb: [[f32; N]; 3],
    pub(crate) lum: [f32; N],
    pub(crate) log: [f32; N],
    pub(crate) post: [f32; N],
    pub(crate) kappa: [f32; N],
}

impl BlockOut {
    pub(crate) fn new() -> BlockOut {
        BlockOut {
            rgb: [[0.0; N]; 3],
            lum: [0.0; N],
            log: [0.0; N],
            post: [0.0; N],
            kappa: [0.0; N],
        }
    }
}

/// The scaling factors and rod terms of one rendering for a block.
struct Terms {
    /// Whether some lane's `s+` is not 1 (else `sp` is all 1 and kappa = post).
    plus_active: bool,
    /// Whether the cone term is computed (false only in scotopic mode: then 0).
    cones: bool,
    /// Whether some lane's rods are above `t0` (else `s-` of R, `p` and `rod_lum` are 0 and
    /// the rod term is skipped).
    rods: bool,
    smc: [f32; N],
    sp: [f32; N],
    smr: [f32; N],
    /// `r_eff * kl . p` (the rod luminance before `s-`).
    rod_lum: [f32; N],
    /// Eq. 27's `p_c` (only where `rods`).
    p: [[f32; N]; 3],
}

/// The terms of one rendering `rd` for a block. (Built and returned by value: LLVM keeps the
/// arrays in registers; filling a caller's struct in place measured 13% more instructions.)
#[inline(always)]
fn terms<O: Ops>(
    f: &Frame,
    rd: &Rend,
    inp: &BlockIn<'_>,
    c: &[[f32; N]; 3],
    reff: &[f32; N],
    want_plus: bool,
    shared_p: Option<&[[f32; N]; 3]>,
) -> Terms {
    let mut t = Terms {
        plus_active: false,
        cones: f.mode != Mode::Scotopic,
        rods: false,
        smc: [0.0; N],
        sp: [1.0; N],
        smr: [0.0; N],
        rod_lum: [0.0; N],
        p: [[0.0; N]; 3],
    };
    if f.mode != Mode::Scotopic {
        let _ = minus_block::<O>(&rd.cones, inp.y, &mut t.smc);
        if want_plus {
            t.plus_active = plus_block::<O>(&rd.cones, inp.y, &mut t.sp);
        }
    }
    if f.mode != Mode::Photopic {
        // Some lane above t0 (else every lane's s- is exactly 0). Where every lane's taper
        // underflows to 0 the rod term is still computed and multiplied by 0: it is finite,
        // so it adds exactly 0.
        let seen = minus_block::<O>(&rd.rods, inp.r, &mut t.smr);
        t.rods = seen;
        if let (true, Some(p)) = (seen, shared_p) {
            t.p = *p;
        } else if seen {
            // The exponent's test outside the channel loop, so that the loop unrolls.
            if f.sqrt {
                for ch in 0..3 {
                    let (ga, gk) = (rd.ga, rd.gk[ch]);
                    let p = &mut t.p[ch];
                    for i in 0..N {
                        p[i] = 1.0 + ga * c[ch][i] + gk * reff[i];
                    }
                    O::rsqrt(p);
                }
            } else {
                for ch in 0..3 {
                    let (ga, gk) = (rd.ga, rd.gk[ch]);
                    let p = &mut t.p[ch];
                    for i in 0..N {
                        p[i] = fastmath::powf_with::<O>(
                            1.0 + ga * c[ch][i] + gk * reff[i],
                            f.exponent,
                        );
                    }
                }
            }
        }
        if seen {
            for i in 0..N {
                t.rod_lum[i] =
                    reff[i] * (rd.kl[0] * t.p[0][i] + rd.kl[1] * t.p[1][i] + rd.kl[2] * t.p[2][i]);
            }
        }
    }
    t
}

/// Algorithm 1 at `l(inf)` and kappa for one block. `FULL = false` computes only `lum` and
/// `log` (the tone mapper's samples).
#[inline(always)]
pub(crate) fn block<O: Ops, const FULL: bool>(f: &Frame, inp: &BlockIn<'_>, o: &mut BlockOut) {
    #[cfg(target_arch = "x86_64")]
    if O::AVX2 && f.sqrt {
        // SAFETY: `O::AVX2` holds only in the AVX2 + FMA copies, run after the CPU check.
        unsafe { avx2::block::<FULL>(f, inp, o) };
        return;
    }
    let mut c = [[0.0f32; N]; 3];
    let mut reff = [0.0f32; N];
    let mut den = [0.0f32; N];
    for i in 0..N {
        c[0][i] = pos(inp.l[i]);
        c[1][i] = pos(inp.m[i]);
        c[2][i] = pos(inp.s[i]);
        let r = pos(inp.r[i]);
        reff[i] = r;
        // At least 1; +inf held at f32::MAX so that its reciprocal is finite.
        let dd = 1.0 + r * f.inv_h;
        den[i] = if dd < f32::MAX { dd } else { f32::MAX };
    }
    O::rcp(&mut den);
    for i in 0..N {
        reff[i] *= den[i];
    }
    let mut ycc = [0.0f32; N];
    if f.mode != Mode::Scotopic {
        let cy = f.cones.y;
        for i in 0..N {
            ycc[i] = cy[0] * inp.l[i] + cy[1] * inp.m[i] + cy[2] * inp.s[i];
        }
    }
    let g = terms::<O>(f, &f.goal, inp, &c, &reff, FULL, None);
    for i in 0..N {
        o.lum[i] = ycc[i] * g.smc[i] + g.rod_lum[i] * g.smr[i];
    }
    if FULL {
        let cm = f.cones.m;
        let k = f.goal.k;
        // Each term only where some lane has it (the skipped one is exactly 0).
        for ch in 0..3 {
            let out = &mut o.rgb[ch];
            if g.cones {
                for i in 0..N {
                    out[i] = (cm[ch][0] * inp.l[i] + cm[ch][1] * inp.m[i] + cm[ch][2] * inp.s[i])
                        * g.smc[i];
                }
            } else {
                *out = [0.0; N];
            }
            if g.rods {
                for i in 0..N {
                    let rod = reff[i]
                        * (k[ch][0] * g.p[0][i] + k[ch][1] * g.p[1][i] + k[ch][2] * g.p[2][i]);
                    out[i] += rod * g.smr[i];
                }
            }
        }
    }
    // (No closures here: a closure is not inlined into the target-feature copies and would
    // be compiled for the baseline instruction set.)
    let mut now = None;
    if FULL {
        if let Some(rd) = &f.now {
            // Equal pupils: the goal's gain control, where it computed one.
            let shared = (f.share_gain && g.rods).then_some(&g.p);
            let t = terms::<O>(f, rd, inp, &c, &reff, true, shared);
            let mut lum_t = [0.0f32; N];
            for i in 0..N {
                lum_t[i] = pos(ycc[i] * t.smc[i] + t.rod_lum[i] * t.smr[i]) * t.sp[i];
            }
            now = Some(lum_t);
        }
    }
    // Most blocks have no saturated pixel (one 16-byte test).
    let unmasked = no_mask(inp.mask);
    if !unmasked {
        for i in 0..N {
            o.lum[i] = if inp.mask[i] == 0 { o.lum[i] } else { 0.0 };
        }
    }
    for i in 0..N {
        let lk = o.lum[i];
        let valid = (f32::MIN_POSITIVE..f32::INFINITY).contains(&lk);
        let safe_log = if lk > f32::MIN_POSITIVE {
            lk
        } else {
            f32::MIN_POSITIVE
        };
        let lg = fastmath::log10_with::<O>(safe_log);
        o.log[i] = if valid { lg } else { f32::NEG_INFINITY };
        o.lum[i] = lk;
    }
    if FULL {
        if !unmasked {
            for i in 0..N {
                let keep = inp.mask[i] == 0;
                for ch in 0..3 {
                    o.rgb[ch][i] = if keep { o.rgb[ch][i] } else { 0.0 };
                }
            }
        }
        match &now {
            None => {
                for i in 0..N {
                    let lk = o.lum[i];
                    o.post[i] = if lk > 0.0 { g.sp[i] } else { 0.0 };
                    o.kappa[i] = if o.log[i] > f32::NEG_INFINITY {
                        1.0
                    } else {
                        0.0
                    };
                }
            }
            Some(num) => {
                // post = num / lum by [`Ops::rcp`]; the denominator held at the smallest
                // normal (a subnormal luminance is below every threshold the log keeps).
                let mut inv = [0.0f32; N];
                for i in 0..N {
                    let lk = o.lum[i];
                    inv[i] = if lk > f32::MIN_POSITIVE {
                        lk
                    } else {
                        f32::MIN_POSITIVE
                    };
                }
                O::rcp(&mut inv);
                for i in 0..N {
                    let visible = o.lum[i] > 0.0;
                    o.post[i] = if visible { num[i] * inv[i] } else { 0.0 };
                }
                // kappa = post / s+ (for the report), a division only where s+ is not 1.
                if g.plus_active {
                    for i in 0..N {
                        let kappa = o.post[i] / g.sp[i];
                        o.kappa[i] = if o.log[i] > f32::NEG_INFINITY {
                            kappa
                        } else {
                            0.0
                        };
                    }
                } else {
                    for i in 0..N {
                        o.kappa[i] = if o.log[i] > f32::NEG_INFINITY {
                            o.post[i]
                        } else {
                            0.0
                        };
                    }
                }
            }
        }
    }
}

/// [`block`] written with AVX2 and FMA intrinsics (the `Avx2` copies, default gain exponent):
/// the skips decided on all [`N`] lanes, then the whole pixel computed 8 lanes (one vector)
/// at a time, so that every intermediate stays in the 16 vector registers. The same
/// arithmetic as the generic code in the same order (fused where written `fma`); the
/// generic block spilled most of its 16-lane arrays and LLVM's SLP vectoriser split its
/// lane loops into 8 + 4 + 2 + 1 + 1-wide pieces.
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{fastmath, BlockIn, BlockOut, Frame, Mode, Rend, ScaleF32, N};

    // The decisions read a block as two vectors.
    const _: () = assert!(N == 16);
    use std::arch::x86_64::*;

    type F = __m256;

    /// Where a block's lanes lie against a taper `(t0, t1)`.
    #[derive(Clone, Copy, PartialEq, Eq)]
    enum Side {
        /// Every lane at or below `t0` (or NaN): `s-` is exactly 0.
        Below,
        /// Every lane at or above `t1`: exactly 1.
        Above,
        /// Some lane needs the taper.
        Taper,
    }

    /// The [`Side`] of a block's `x` (two compares and lane-mask moves per vector).
    #[inline(always)]
    fn side(s: &ScaleF32, x: &[f32; N]) -> Side {
        // SAFETY: loads at 0..8 and 8..16 of an N = 16 array (the caller: AVX2 copies).
        unsafe {
            let (x0, x1) = (
                _mm256_loadu_ps(x.as_ptr()),
                _mm256_loadu_ps(x.as_ptr().add(8)),
            );
            let (t0, t1) = (sp(s.t0), sp(s.t1));
            let hi = _mm256_and_ps(
                _mm256_cmp_ps::<_CMP_GE_OQ>(x0, t1),
                _mm256_cmp_ps::<_CMP_GE_OQ>(x1, t1),
            );
            if _mm256_movemask_ps(hi) == 0xff {
                return Side::Above;
            }
            // Above t0 (NaN is not).
            let above = _mm256_or_ps(
                _mm256_cmp_ps::<_CMP_GT_OQ>(x0, t0),
                _mm256_cmp_ps::<_CMP_GT_OQ>(x1, t0),
            );
            if _mm256_movemask_ps(above) == 0 {
                Side::Below
            } else {
                Side::Taper
            }
        }
    }

    /// Whether some lane of a block's `x` is at or above `t2`.
    #[inline(always)]
    fn any_plus(s: &ScaleF32, x: &[f32; N]) -> bool {
        // SAFETY: as in `side`.
        unsafe {
            let t2 = sp(s.t2);
            let ge = _mm256_or_ps(
                _mm256_cmp_ps::<_CMP_GE_OQ>(_mm256_loadu_ps(x.as_ptr()), t2),
                _mm256_cmp_ps::<_CMP_GE_OQ>(_mm256_loadu_ps(x.as_ptr().add(8)), t2),
            );
            _mm256_movemask_ps(ge) != 0
        }
    }

    /// One rendering's block-wide decisions.
    #[derive(Clone, Copy)]
    struct Sides {
        cones: Side,
        rods: Side,
        plus: bool,
    }

    impl Sides {
        #[inline(always)]
        fn of(f: &Frame, rd: &Rend, inp: &BlockIn<'_>, want_plus: bool) -> Sides {
            let cones = f.mode != Mode::Scotopic;
            Sides {
                cones: if cones {
                    side(&rd.cones, inp.y)
                } else {
                    Side::Below
                },
                rods: if f.mode != Mode::Photopic {
                    side(&rd.rods, inp.r)
                } else {
                    Side::Below
                },
                plus: cones && want_plus && any_plus(&rd.cones, inp.y),
            }
        }
        /// The rod term is computed where some lane is above the rods' `t0` (where every
        /// lane's taper underflows to 0 it is finite and multiplied by 0: it adds exactly 0).
        #[inline(always)]
        fn rods_seen(&self) -> bool {
            self.rods != Side::Below
        }
    }

    // Every function below is inlined into `block` (called only from the AVX2 + FMA copies).
    #[inline(always)]
    unsafe fn sp(v: f32) -> F {
        unsafe { _mm256_set1_ps(v) }
    }

    /// `1 / x`: the estimate and one Newton step (as `simd::Avx2::rcp`).
    #[inline(always)]
    unsafe fn rcp(v: F) -> F {
        unsafe {
            let r = _mm256_rcp_ps(v);
            let e = _mm256_fnmadd_ps(v, r, sp(1.0));
            _mm256_fmadd_ps(r, e, r)
        }
    }

    /// `1 / sqrt(x)` (as `simd::Avx2::rsqrt`).
    #[inline(always)]
    unsafe fn rsqrt(x: F) -> F {
        unsafe {
            let v = _mm256_min_ps(x, sp(f32::MAX));
            let y = _mm256_rsqrt_ps(v);
            let h = _mm256_mul_ps(sp(0.5), v);
            let t = _mm256_fnmadd_ps(_mm256_mul_ps(h, y), y, sp(1.5));
            _mm256_mul_ps(y, t)
        }
    }

    /// `fastmath::exp2_with` on 8 lanes.
    #[inline(always)]
    unsafe fn exp2(x: F) -> F {
        unsafe {
            // max/min return their second operand on NaN: NaN counts as -126.
            let x = _mm256_min_ps(_mm256_max_ps(x, sp(-126.0)), sp(127.0));
            let big = _mm256_add_ps(x, sp(fastmath::ROUND_MAGIC));
            let n = _mm256_sub_ps(big, sp(fastmath::ROUND_MAGIC));
            let f = _mm256_sub_ps(x, n);
            let c = fastmath::EXP2_C;
            let mut p = sp(c[5]);
            for k in (0..5).rev() {
                p = _mm256_fmadd_ps(p, f, sp(c[k]));
            }
            let e = _mm256_add_epi32(
                _mm256_sub_epi32(
                    _mm256_castps_si256(big),
                    _mm256_set1_epi32(fastmath::ROUND_MAGIC_BITS),
                ),
                _mm256_set1_epi32(127),
            );
            _mm256_mul_ps(p, _mm256_castsi256_ps(_mm256_slli_epi32::<23>(e)))
        }
    }

    /// `fastmath::log2_with` on 8 lanes (positive normal inputs).
    #[inline(always)]
    unsafe fn log2(x: F) -> F {
        unsafe {
            let bits = _mm256_castps_si256(x);
            let e = _mm256_sub_epi32(
                _mm256_and_si256(_mm256_srli_epi32::<23>(bits), _mm256_set1_epi32(0xff)),
                _mm256_set1_epi32(127),
            );
            let m = _mm256_castsi256_ps(_mm256_or_si256(
                _mm256_and_si256(bits, _mm256_set1_epi32(0x007f_ffff)),
                _mm256_set1_epi32(0x3f80_0000),
            ));
            let big = _mm256_cmp_ps::<_CMP_GT_OQ>(m, sp(std::f32::consts::SQRT_2));
            let m = _mm256_blendv_ps(m, _mm256_mul_ps(sp(0.5), m), big);
            // big is all ones (-1) where the exponent grows by one.
            let e = _mm256_sub_epi32(e, _mm256_castps_si256(big));
            let t = _mm256_sub_ps(m, sp(1.0));
            let c = fastmath::LOG2_P;
            let mut p = sp(c[7]);
            for k in (0..7).rev() {
                p = _mm256_fmadd_ps(p, t, sp(c[k]));
            }
            _mm256_fmadd_ps(t, p, _mm256_cvtepi32_ps(e))
        }
    }

    /// `s-` of one vector of a block on `side` (the generic `minus_block`'s arithmetic).
    #[inline(always)]
    unsafe fn minus(s: &ScaleF32, side: Side, x: F) -> F {
        unsafe {
            match side {
                Side::Below => return _mm256_setzero_ps(),
                Side::Above => return sp(1.0),
                Side::Taper => {}
            }
            let a = _mm256_sub_ps(x, sp(s.t0));
            let b = _mm256_sub_ps(x, sp(s.t1));
            let q = _mm256_mul_ps(sp(s.w), _mm256_add_ps(a, b));
            // min returns its second operand on NaN: -MIN_POSITIVE, as the select.
            let d = rcp(_mm256_min_ps(_mm256_mul_ps(a, b), sp(-f32::MIN_POSITIVE)));
            let z = _mm256_mul_ps(q, d);
            let zc = _mm256_min_ps(z, sp(40.0));
            let e = rcp(_mm256_add_ps(
                exp2(_mm256_mul_ps(zc, sp(std::f32::consts::LOG2_E))),
                sp(1.0),
            ));
            let v = _mm256_and_ps(_mm256_cmp_ps::<_CMP_LT_OQ>(z, sp(40.0)), e);
            let v = _mm256_and_ps(_mm256_cmp_ps::<_CMP_GT_OQ>(x, sp(s.t0)), v);
            _mm256_blendv_ps(v, sp(1.0), _mm256_cmp_ps::<_CMP_GE_OQ>(x, sp(s.t1)))
        }
    }

    /// `s+` of one vector (1 when the block has no lane at or above `t2`).
    #[inline(always)]
    unsafe fn plus(s: &ScaleF32, active: bool, x: F) -> F {
        unsafe {
            if !active {
                return sp(1.0);
            }
            let u = _mm256_mul_ps(_mm256_max_ps(x, sp(s.t2)), sp(s.inv_t2));
            let base = _mm256_add_ps(_mm256_sub_ps(u, sp(1.0)), sp(s.c));
            let pw = exp2(_mm256_mul_ps(sp(s.alpha1), log2(base)));
            let v = _mm256_div_ps(_mm256_sub_ps(_mm256_add_ps(sp(1.0), pw), sp(s.c_pow)), u);
            _mm256_blendv_ps(sp(1.0), v, _mm256_cmp_ps::<_CMP_GE_OQ>(x, sp(s.t2)))
        }
    }

    /// `v s` for `s` an `s-` of a block on `side` (exactly `v` where `s` is 1).
    #[inline(always)]
    unsafe fn times(v: F, s: F, side: Side) -> F {
        unsafe {
            if side == Side::Above {
                v
            } else {
                _mm256_mul_ps(v, s)
            }
        }
    }

    /// `v s + acc` for `s` an `s-` of a block on `side`, fused: `acc + v` where `s` is 1,
    /// `acc` where the block is below the taper (`v` is then a rod term: 0 or finite).
    #[inline(always)]
    unsafe fn times_add(v: F, s: F, side: Side, acc: F) -> F {
        unsafe {
            match side {
                Side::Above => _mm256_add_ps(acc, v),
                Side::Below => acc,
                Side::Taper => _mm256_fmadd_ps(v, s, acc),
            }
        }
    }

    /// Eq. 27's `p_c` (exponent -0.5).
    #[inline(always)]
    unsafe fn gain(rd: &Rend, c: &[F; 3], reff: F) -> [F; 3] {
        unsafe {
            let mut p = [_mm256_setzero_ps(); 3];
            for ch in 0..3 {
                let b = _mm256_fmadd_ps(sp(rd.ga), c[ch], sp(1.0));
                p[ch] = rsqrt(_mm256_fmadd_ps(sp(rd.gk[ch]), reff, b));
            }
            p
        }
    }

    /// `r_eff * (w . p)`.
    #[inline(always)]
    unsafe fn dot_r(w: &[f32; 3], p: &[F; 3], reff: F) -> F {
        unsafe {
            let d = _mm256_fmadd_ps(
                sp(w[2]),
                p[2],
                _mm256_fmadd_ps(sp(w[1]), p[1], _mm256_mul_ps(sp(w[0]), p[0])),
            );
            _mm256_mul_ps(reff, d)
        }
    }

    /// `w . (l, m, s)`.
    #[inline(always)]
    unsafe fn dot3(w: &[f32; 3], l: F, m: F, s: F) -> F {
        unsafe {
            _mm256_fmadd_ps(
                sp(w[2]),
                s,
                _mm256_fmadd_ps(sp(w[1]), m, _mm256_mul_ps(sp(w[0]), l)),
            )
        }
    }

    /// [`super::block`] for one block (`f.sqrt`: the exponent -0.5).
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA.
    #[inline(always)]
    pub(super) unsafe fn block<const FULL: bool>(f: &Frame, inp: &BlockIn<'_>, o: &mut BlockOut) {
        let goal = Sides::of(f, &f.goal, inp, FULL);
        let now = match (&f.now, FULL) {
            (Some(rd), true) => Some((rd, Sides::of(f, rd, inp, true))),
            _ => None,
        };
        let unmasked = super::no_mask(inp.mask);
        let cones = f.mode != Mode::Scotopic;
        // SAFETY (whole block): loads and stores at h * 8 .. h * 8 + 8 <= N of N-lane arrays;
        // the intrinsics need AVX2 and FMA (the caller's contract).
        unsafe {
            let zero = _mm256_setzero_ps();
            for h in 0..N / 8 {
                let off = h * 8;
                // (No closures: one might not be inlined into the target-feature copy.)
                let (l, m, s, r, y) = (
                    _mm256_loadu_ps(inp.l.as_ptr().add(off)),
                    _mm256_loadu_ps(inp.m.as_ptr().add(off)),
                    _mm256_loadu_ps(inp.s.as_ptr().add(off)),
                    _mm256_loadu_ps(inp.r.as_ptr().add(off)),
                    _mm256_loadu_ps(inp.y.as_ptr().add(off)),
                );
                // max returns its second operand on NaN: pos() of the generic code.
                let c = [
                    _mm256_max_ps(l, zero),
                    _mm256_max_ps(m, zero),
                    _mm256_max_ps(s, zero),
                ];
                let rr = _mm256_max_ps(r, zero);
                let den = _mm256_min_ps(_mm256_fmadd_ps(rr, sp(f.inv_h), sp(1.0)), sp(f32::MAX));
                let reff = _mm256_mul_ps(rr, rcp(den));
                let ycc = if cones {
                    dot3(&f.cones.y, l, m, s)
                } else {
                    zero
                };
                let smc = minus(&f.goal.cones, goal.cones, y);
                let smr = minus(&f.goal.rods, goal.rods, r);
                let spl = plus(&f.goal.cones, goal.plus, y);
                let (p, rl) = if goal.rods_seen() {
                    let p = gain(&f.goal, &c, reff);
                    let rl = dot_r(&f.goal.kl, &p, reff);
                    (p, rl)
                } else {
                    ([zero; 3], zero)
                };
                let keep = if unmasked {
                    _mm256_castsi256_ps(_mm256_set1_epi32(-1))
                } else {
                    let b = _mm_loadl_epi64(inp.mask.as_ptr().add(off) as *const __m128i);
                    let w = _mm256_cvtepu8_epi32(b);
                    _mm256_castsi256_ps(_mm256_cmpeq_epi32(w, _mm256_setzero_si256()))
                };
                let lum = _mm256_and_ps(
                    keep,
                    times_add(rl, smr, goal.rods, times(ycc, smc, goal.cones)),
                );
                _mm256_storeu_ps(o.lum.as_mut_ptr().add(off), lum);
                let valid = _mm256_and_ps(
                    _mm256_cmp_ps::<_CMP_GE_OQ>(lum, sp(f32::MIN_POSITIVE)),
                    _mm256_cmp_ps::<_CMP_LT_OQ>(lum, sp(f32::INFINITY)),
                );
                let lg = _mm256_mul_ps(
                    log2(_mm256_max_ps(lum, sp(f32::MIN_POSITIVE))),
                    sp(std::f32::consts::LOG10_2),
                );
                let log = _mm256_blendv_ps(sp(f32::NEG_INFINITY), lg, valid);
                _mm256_storeu_ps(o.log.as_mut_ptr().add(off), log);
                if !FULL {
                    continue;
                }
                let cm = f.cones.m;
                let k = f.goal.k;
                for ch in 0..3 {
                    let mut out = if cones {
                        times(dot3(&cm[ch], l, m, s), smc, goal.cones)
                    } else {
                        zero
                    };
                    if goal.rods_seen() {
                        out = times_add(dot_r(&k[ch], &p, reff), smr, goal.rods, out);
                    }
                    _mm256_storeu_ps(o.rgb[ch].as_mut_ptr().add(off), _mm256_and_ps(keep, out));
                }
                let visible = _mm256_cmp_ps::<_CMP_GT_OQ>(lum, zero);
                let counted = _mm256_cmp_ps::<_CMP_GT_OQ>(log, sp(f32::NEG_INFINITY));
                let (post, kappa) = match now {
                    Some((rd, sn)) => {
                        let smc_t = minus(&rd.cones, sn.cones, y);
                        let smr_t = minus(&rd.rods, sn.rods, r);
                        let sp_t = plus(&rd.cones, sn.plus, y);
                        let rl_t = if !sn.rods_seen() {
                            zero
                        } else if f.share_gain && goal.rods_seen() {
                            // Equal pupils: the same gain control and luminance row.
                            rl
                        } else {
                            dot_r(&rd.kl, &gain(rd, &c, reff), reff)
                        };
                        let lum_t = times_add(rl_t, smr_t, sn.rods, times(ycc, smc_t, sn.cones));
                        let num = _mm256_max_ps(lum_t, zero);
                        // s+ is exactly 1 where the block has no lane at t2.
                        let num = if sn.plus {
                            _mm256_mul_ps(num, sp_t)
                        } else {
                            num
                        };
                        let inv = rcp(_mm256_max_ps(lum, sp(f32::MIN_POSITIVE)));
                        let post = _mm256_and_ps(visible, _mm256_mul_ps(num, inv));
                        let kappa = if goal.plus {
                            _mm256_div_ps(post, spl)
                        } else {
                            post
                        };
                        (post, _mm256_and_ps(counted, kappa))
                    }
                    None => (_mm256_and_ps(visible, spl), _mm256_and_ps(counted, sp(1.0))),
                };
                _mm256_storeu_ps(o.post.as_mut_ptr().add(off), post);
                _mm256_storeu_ps(o.kappa.as_mut_ptr().add(off), kappa);
            }
        }
    }
}

/// One row's outputs of pass 2, all of the row's length.
pub(crate) struct RowOut<'a> {
    pub(crate) rgb: [&'a mut [f32]; 3],
    pub(crate) lum: &'a mut [f32],
    pub(crate) log: &'a mut [f32],
    pub(crate) post: &'a mut [f32],
}

/// One row's inputs (L, M, S, R, Y and the saturation mask), all of one length; with `yw`
/// set, Y is not read (`lmsry[4]` may be empty) but computed as `yw[0] L + yw[1] M`.
#[derive(Clone, Copy)]
pub(crate) struct RowIn<'a> {
    pub(crate) lmsry: [&'a [f32]; 5],
    pub(crate) mask: &'a [u8],
    pub(crate) yw: Option<[f32; 2]>,
}

impl RowIn<'_> {
    /// The photopic luminance of pixel `i`.
    #[inline(always)]
    fn y(&self, i: usize) -> f32 {
        match self.yw {
            None => self.lmsry[4][i],
            Some([a, b]) => a * self.lmsry[0][i] + b * self.lmsry[1][i],
        }
    }
}

/// What a row adds to the frame's report: pixels taking part, and their kappa sum.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(crate) struct RowAcc {
    pub(crate) visible: u64,
    pub(crate) kappa_sum: f64,
}

/// Whether no lane of a block's mask is set (one OR reduction of the bytes).
#[inline(always)]
fn no_mask(m: &[u8; N]) -> bool {
    let mut any = 0u8;
    for &v in m {
        any |= v;
    }
    any == 0
}

#[inline(always)]
fn lanes(s: &[f32]) -> &[f32; N] {
    // Callers pass exactly N values (`chunks_exact` or a padded block).
    s.try_into().expect("a block of N lanes")
}

/// Where [`for_blocks`] puts each block's results (a trait, not a closure: see [`block`]).
trait Store {
    fn store(&mut self, x: usize, n: usize, o: &BlockOut);
}

/// Pass 2's row outputs and counts (per lane over the row, summed at its end: a sum across
/// the lanes of every block cost more instructions than the block's stores).
struct FullStore<'a, 'b> {
    out: &'a mut RowOut<'b>,
    visible: [u32; N],
    kappa: [f32; N],
}

impl Store for FullStore<'_, '_> {
    #[inline(always)]
    fn store(&mut self, x: usize, n: usize, o: &BlockOut) {
        let out = &mut *self.out;
        for ch in 0..3 {
            out.rgb[ch][x..x + n].copy_from_slice(&o.rgb[ch][..n]);
        }
        out.lum[x..x + n].copy_from_slice(&o.lum[..n]);
        out.log[x..x + n].copy_from_slice(&o.log[..n]);
        out.post[x..x + n].copy_from_slice(&o.post[..n]);
        // Lanes past n are padding: masked, so not visible and of kappa 0.
        for i in 0..N {
            let vis = o.log[i] > f32::NEG_INFINITY;
            self.visible[i] = self.visible[i].wrapping_add(u32::from(vis));
            self.kappa[i] += o.kappa[i];
        }
    }
}

/// Pass 1's log row.
struct LogStore<'a>(&'a mut [f32]);

impl Store for LogStore<'_> {
    #[inline(always)]
    fn store(&mut self, x: usize, n: usize, o: &BlockOut) {
        self.0[x..x + n].copy_from_slice(&o.log[..n]);
    }
}

/// Runs the block kernel on every block of the row (a padded block for the tail) and hands
/// each result to `sink`: the body of the row drivers below.
#[inline(always)]
fn for_blocks<O: Ops, const FULL: bool, S: Store>(fr: &Frame, inp: RowIn<'_>, sink: &mut S) {
    let w = inp.mask.len();
    let mut o = BlockOut::new();
    let mut x = 0;
    let mut yc = [0.0f32; N];
    while x + N <= w {
        let [l, m, s, r] = [
            lanes(&inp.lmsry[0][x..x + N]),
            lanes(&inp.lmsry[1][x..x + N]),
            lanes(&inp.lmsry[2][x..x + N]),
            lanes(&inp.lmsry[3][x..x + N]),
        ];
        let y = match inp.yw {
            None => lanes(&inp.lmsry[4][x..x + N]),
            Some([a, b]) => {
                for i in 0..N {
                    yc[i] = a * l[i] + b * m[i];
                }
                &yc
            }
        };
        let mask: &[u8; N] = inp.mask[x..x + N].try_into().expect("N lanes");
        let bin = BlockIn {
            l,
            m,
            s,
            r,
            y,
            mask,
        };
        block::<O, FULL>(fr, &bin, &mut o);
        sink.store(x, N, &o);
        x += N;
    }
    if x < w {
        let n = w - x;
        let mut pad = [[0.0f32; N]; 5];
        for (p, src) in pad.iter_mut().zip(&inp.lmsry[..4]) {
            p[..n].copy_from_slice(&src[x..w]);
        }
        for i in 0..n {
            pad[4][i] = inp.y(x + i);
        }
        // Padding lanes are masked: they compute zeros and are not stored.
        let mut mask = [1u8; N];
        mask[..n].copy_from_slice(&inp.mask[x..w]);
        let [l, m, s, r, y] = &pad;
        block::<O, FULL>(
            fr,
            &BlockIn {
                l,
                m,
                s,
                r,
                y,
                mask: &mask,
            },
            &mut o,
        );
        sink.store(x, n, &o);
    }
}

multiversion_ops! {
    /// Pass 2's kernel on one row (vector; see [`reference_row`]).
    fn full_row_simd<O>(fr: &Frame, inp: RowIn<'_>, out: &mut RowOut<'_>) -> RowAcc {
        let mut sink = FullStore { out, visible: [0; N], kappa: [0.0; N] };
        for_blocks::<O, true, _>(fr, inp, &mut sink);
        // A row has at most a few thousand pixels per lane's count; the lane sums of kappa
        // (each over w / N values) lose under 1e-5 relative in f32.
        let mut acc = RowAcc::default();
        for i in 0..N {
            acc.visible += u64::from(sink.visible[i]);
            acc.kappa_sum += f64::from(sink.kappa[i]);
        }
        acc
    }
}

multiversion_ops! {
    /// Pass 1's kernel on one row of samples: `log10` of the luminance at `l(inf)` (vector;
    /// see [`reference_log_row`]).
    fn log_row_simd<O>(fr: &Frame, inp: RowIn<'_>, log: &mut [f32]) {
        for_blocks::<O, false, _>(fr, inp, &mut LogStore(log));
    }
}

/// The per-pixel reference of pass 2: [`Kernel::pixel`] and the masking rules.
pub(crate) fn reference_row(k: &Kernel, inp: RowIn<'_>, out: &mut RowOut<'_>) -> RowAcc {
    let mut acc = RowAcc::default();
    let [l, m, s, r, _] = inp.lmsry;
    for i in 0..inp.mask.len() {
        let o = k.pixel([l[i], m[i], s[i], r[i]], inp.y(i));
        let keep = inp.mask[i] == 0;
        for ch in 0..3 {
            out.rgb[ch][i] = if keep { o.hdr[ch] } else { 0.0 };
        }
        let lum = if keep { o.lum } else { 0.0 };
        out.lum[i] = lum;
        out.post[i] = if keep { o.post } else { 0.0 };
        let valid = (f32::MIN_POSITIVE..f32::INFINITY).contains(&lum);
        out.log[i] = if valid {
            fastmath::log10(lum)
        } else {
            f32::NEG_INFINITY
        };
        if valid {
            acc.visible += 1;
            acc.kappa_sum += f64::from(o.kappa);
        }
    }
    acc
}

/// The per-pixel reference of pass 1.
pub(crate) fn reference_log_row(k: &Kernel, inp: RowIn<'_>, log: &mut [f32]) {
    let [l, m, s, r, _] = inp.lmsry;
    for i in 0..inp.mask.len() {
        let o = k.pixel_adapted([l[i], m[i], s[i], r[i]], inp.y(i));
        let lum = if inp.mask[i] == 0 { o.lum } else { 0.0 };
        log[i] = if (f32::MIN_POSITIVE..f32::INFINITY).contains(&lum) {
            fastmath::log10(lum)
        } else {
            f32::NEG_INFINITY
        };
    }
}

/// Pass 2's kernel on one row with the instruction set `isa` (`Scalar`: the reference).
pub(crate) fn full_row(
    isa: Isa,
    k: &Kernel,
    fr: &Frame,
    inp: RowIn<'_>,
    out: &mut RowOut<'_>,
) -> RowAcc {
    match isa {
        Isa::Scalar => reference_row(k, inp, out),
        _ => full_row_simd(isa, fr, inp, out),
    }
}

/// Pass 1's kernel on one row of samples with the instruction set `isa`.
pub(crate) fn log_row(isa: Isa, k: &Kernel, fr: &Frame, inp: RowIn<'_>, log: &mut [f32]) {
    match isa {
        Isa::Scalar => reference_log_row(k, inp, log),
        _ => log_row_simd(isa, fr, inp, log),
    }
}

/// Gamut mapping of one linear display RGB pixel (docs/model.md, "Night colours"): the colour
/// is moved toward the grey of its own luminance `Y = yw . c` (display luminance weights)
/// just far enough that no channel is negative and, with `clip_high`, none above 1 (the
/// 8-bit display's cube): `c' = Y + t (c - Y)` with the largest `t` in [0, 1] that fits. Hue
/// (the direction from grey) and luminance are kept; a pixel with `Y >= 1` becomes white and
/// one with `Y <= 0` black. NaN channels pass through (the encoder maps them to 0).
#[inline(always)]
pub fn gamut_map(c: [f32; 3], yw: [f32; 3], clip_high: bool) -> [f32; 3] {
    let y = yw[0] * c[0] + yw[1] * c[1] + yw[2] * c[2];
    let mn = c[0].min(c[1]).min(c[2]);
    let mx = c[0].max(c[1]).max(c[2]);
    // Lower side: Y + t (mn - Y) >= 0, i.e. t <= Y / (Y - mn) when mn < 0.
    let d_lo = y - mn;
    let t_lo = if mn < 0.0 {
        y / if d_lo > 0.0 { d_lo } else { 1.0 }
    } else {
        1.0
    };
    // Upper side: Y + t (mx - Y) <= 1, i.e. t <= (1 - Y) / (mx - Y) when mx > 1.
    let d_hi = mx - y;
    let t_hi = if clip_high && mx > 1.0 {
        (1.0 - y) / if d_hi > 0.0 { d_hi } else { 1.0 }
    } else {
        1.0
    };
    let t = if t_lo < t_hi { t_lo } else { t_hi };
    let t = if t > 0.0 { t } else { 0.0 };
    let t = if t < 1.0 { t } else { 1.0 };
    // In-gamut colours (t = 1) pass through bit for bit.
    let keep = t >= 1.0;
    let m = |v: f32| if keep { v } else { y + t * (v - y) };
    [m(c[0]), m(c[1]), m(c[2])]
}

/// Per-frame constants of the final step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct FinishK {
    /// The mesopic compression factor.
    pub(crate) dim: f32,
    /// Display luminance weights of RGB (for the gamut mapping).
    pub(crate) yw: [f32; 3],
}

/// One row of the final step's inputs.
#[derive(Clone, Copy)]
pub(crate) struct FinishIn<'a> {
    pub(crate) gains: &'a [f32],
    pub(crate) post: &'a [f32],
    pub(crate) rgb: [&'a [f32]; 3],
    pub(crate) mask: &'a [u8],
}

#[inline(always)]
fn finish_pixel(k: &FinishK, inp: &FinishIn<'_>, x: usize, clip_high: bool) -> [f32; 3] {
    let f = inp.gains[x] * inp.post[x] * k.dim;
    gamut_map(
        [inp.rgb[0][x] * f, inp.rgb[1][x] * f, inp.rgb[2][x] * f],
        k.yw,
        clip_high,
    )
}

multiversion! {
    /// `f_t = gain * post * dim * hdr`, gamut mapping and the saturation mask of one row, into
    /// the three planar rows of `lin` (each `w` long; saturated pixels 1, the encoder's 255).
    /// Returns the row's saturated pixels.
    fn finish_map_simd(k: &FinishK, inp: FinishIn<'_>, lin: &mut [f32]) -> u64 {
        let w = inp.mask.len();
        let mut saturated = 0u32;
        let (l0, rest) = lin.split_at_mut(w);
        let (l1, l2) = rest.split_at_mut(w);
        let l2 = &mut l2[..w];
        // Blocks of N: the gamut mapping (two divisions a pixel) only runs on blocks with a
        // pixel outside the cube; it leaves in-gamut pixels bit for bit unchanged, so the
        // skip changes nothing.
        let full = w - w % N;
        for x0 in (0..full).step_by(N) {
            let r = x0..x0 + N;
            let (g, p) = (lanes(&inp.gains[r.clone()]), lanes(&inp.post[r.clone()]));
            let rgb = [
                lanes(&inp.rgb[0][r.clone()]),
                lanes(&inp.rgb[1][r.clone()]),
                lanes(&inp.rgb[2][r.clone()]),
            ];
            let mut c = [[0.0f32; N]; 3];
            let mut outside = false;
            for i in 0..N {
                let f = g[i] * p[i] * k.dim;
                for ch in 0..3 {
                    let v = rgb[ch][i] * f;
                    c[ch][i] = v;
                    outside |= !(0.0..=1.0).contains(&v);
                }
            }
            if outside {
                for i in 0..N {
                    let m = gamut_map([c[0][i], c[1][i], c[2][i]], k.yw, true);
                    for ch in 0..3 {
                        c[ch][i] = m[ch];
                    }
                }
            }
            let mask: &[u8; N] = inp.mask[r].try_into().expect("N lanes");
            // Most blocks have no saturated pixel: one 16-byte test, then plain stores.
            if no_mask(mask) {
                l0[x0..x0 + N].copy_from_slice(&c[0]);
                l1[x0..x0 + N].copy_from_slice(&c[1]);
                l2[x0..x0 + N].copy_from_slice(&c[2]);
                continue;
            }
            for i in 0..N {
                let white = mask[i] != 0;
                saturated = saturated.wrapping_add(u32::from(white));
                l0[x0 + i] = if white { 1.0 } else { c[0][i] };
                l1[x0 + i] = if white { 1.0 } else { c[1][i] };
                l2[x0 + i] = if white { 1.0 } else { c[2][i] };
            }
        }
        for x in full..w {
            let c = finish_pixel(k, &inp, x, true);
            let white = inp.mask[x] != 0;
            saturated = saturated.wrapping_add(u32::from(white));
            l0[x] = if white { 1.0 } else { c[0] };
            l1[x] = if white { 1.0 } else { c[1] };
            l2[x] = if white { 1.0 } else { c[2] };
        }
        u64::from(saturated)
    }
}

multiversion! {
    /// The three planar linear rows of `lin` (each `out.len() / 3` long) to interleaved 8-bit
    /// RGB through the encoder's table (any instruction set: the index arithmetic vectorises,
    /// the table loads are scalar).
    fn encode_rows_auto(enc: &super::encode::Encoder, lin: &[f32], out: &mut [u8]) {
        let w = out.len() / 3;
        let (l0, rest) = lin.split_at(w);
        let (l1, l2) = rest.split_at(w);
        for (x, px) in out.chunks_exact_mut(3).enumerate() {
            px[0] = enc.encode(l0[x]);
            px[1] = enc.encode(l1[x]);
            px[2] = enc.encode(l2[x]);
        }
    }
}

/// [`encode_rows_auto`] with AVX2: per 8 pixels and channel one gather from the table, the
/// three codes packed into 24 interleaved bytes by one byte shuffle and one lane permute.
///
/// # Safety
/// The CPU must have AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn encode_rows_avx2(enc: &super::encode::Encoder, lin: &[f32], out: &mut [u8]) {
    use std::arch::x86_64::*;
    let w = (out.len() / 3).min(lin.len() / 3);
    let (table, shift, first) = enc.parts();
    let (l0, rest) = lin.split_at(w);
    let (l1, l2) = rest.split_at(w);
    let mut x = 0;
    // SAFETY (whole block): loads read x..x + 8 <= w of rows w long; the 24-byte store writes
    // 3x..3x + 24 <= 3w; every gathered index is clamped to [0, table.len() - 1].
    unsafe {
        let zero = _mm256_setzero_ps();
        let one = _mm256_set1_ps(1.0);
        let off = _mm256_set1_epi32(first as i32 - 1);
        let top = _mm256_set1_epi32(table.len() as i32 - 1);
        let zi = _mm256_setzero_si256();
        let low_mask = _mm256_set1_epi32(((1u32 << shift) - 1) as i32);
        let thr_mask = _mm256_set1_epi32(0x00ff_ffff);
        let sh = _mm_cvtsi32_si128(shift as i32);
        let tp = table.as_ptr() as *const i32;
        // Bytes 0-2 of each of the four pixels of a 128-bit lane to the lane's first 12.
        let pick = _mm256_setr_epi8(
            0, 1, 2, 4, 5, 6, 8, 9, 10, 12, 13, 14, -1, -1, -1, -1, 0, 1, 2, 4, 5, 6, 8, 9, 10, 12,
            13, 14, -1, -1, -1, -1,
        );
        let join = _mm256_setr_epi32(0, 1, 2, 4, 5, 6, 3, 7);
        let code = |v: __m256| -> __m256i {
            // Clamp to [0, 1] with NaN to 0 (max/min return their second operand on NaN).
            let v = _mm256_min_ps(_mm256_max_ps(v, zero), one);
            let bits = _mm256_castps_si256(v);
            let c = _mm256_sub_epi32(_mm256_srl_epi32(bits, sh), off);
            let c = _mm256_min_epi32(_mm256_max_epi32(c, zi), top);
            let e = _mm256_i32gather_epi32::<4>(tp, c);
            let low = _mm256_and_si256(bits, low_mask);
            let thr = _mm256_and_si256(e, thr_mask);
            // low >= thr (both below 2^24: a signed compare is exact) is all ones: subtract.
            let step = _mm256_cmpgt_epi32(thr, low);
            let base = _mm256_srli_epi32::<24>(e);
            _mm256_add_epi32(_mm256_add_epi32(base, _mm256_set1_epi32(1)), step)
        };
        let o = out.as_mut_ptr();
        while x + 8 <= w {
            let r = code(_mm256_loadu_ps(l0.as_ptr().add(x)));
            let g = code(_mm256_loadu_ps(l1.as_ptr().add(x)));
            let b = code(_mm256_loadu_ps(l2.as_ptr().add(x)));
            let px = _mm256_or_si256(
                r,
                _mm256_or_si256(_mm256_slli_epi32::<8>(g), _mm256_slli_epi32::<16>(b)),
            );
            let packed = _mm256_permutevar8x32_epi32(_mm256_shuffle_epi8(px, pick), join);
            _mm_storeu_si128(o.add(3 * x) as *mut __m128i, _mm256_castsi256_si128(packed));
            _mm_storel_epi64(
                o.add(3 * x + 16) as *mut __m128i,
                _mm256_extracti128_si256::<1>(packed),
            );
            x += 8;
        }
    }
    for (i, px) in out[3 * x..3 * w].chunks_exact_mut(3).enumerate() {
        px[0] = enc.encode(l0[x + i]);
        px[1] = enc.encode(l1[x + i]);
        px[2] = enc.encode(l2[x + i]);
    }
}

/// The encoder on one row with `isa` (any but scalar; see [`encode_rows_auto`]).
pub(crate) fn encode_rows(isa: Isa, enc: &super::encode::Encoder, lin: &[f32], out: &mut [u8]) {
    #[cfg(target_arch = "x86_64")]
    if isa == Isa::Avx2 && isa.is_supported() {
        // SAFETY: the CPU has AVX2 (checked).
        unsafe { encode_rows_avx2(enc, lin, out) };
        return;
    }
    encode_rows_auto(isa, enc, lin, out)
}
multiversion! {
    /// The final step into linear display RGB (no encoding; the gamut mapping keeps only the
    /// lower side: values above 1 are kept for HDR outputs). Saturated pixels are 1.
    fn finish_linear_simd(k: &FinishK, inp: FinishIn<'_>, out: &mut [f32]) -> u64 {
        let w = inp.mask.len();
        let mut saturated = 0u32;
        for (x, px) in out[..3 * w].chunks_exact_mut(3).enumerate() {
            let c = finish_pixel(k, &inp, x, false);
            let white = inp.mask[x] != 0;
            saturated = saturated.wrapping_add(u32::from(white));
            px[0] = if white { 1.0 } else { c[0] };
            px[1] = if white { 1.0 } else { c[1] };
            px[2] = if white { 1.0 } else { c[2] };
        }
        u64::from(saturated)
    }
}

/// The final step into 8-bit RGB with `isa` (`Scalar`: per pixel through
/// [`super::encode::Encoder::encode`]). `lin` is scratch of three times the row's length.
/// Returns the row's saturated (white) pixels.
pub(crate) fn finish_rgb8(
    isa: Isa,
    k: &FinishK,
    inp: FinishIn<'_>,
    enc: &super::encode::Encoder,
    lin: &mut [f32],
    out: &mut [u8],
) -> u64 {
    let w = inp.mask.len();
    match isa {
        Isa::Scalar => {
            let mut saturated = 0;
            for (x, px) in out[..3 * w].chunks_exact_mut(3).enumerate() {
                if inp.mask[x] != 0 {
                    px.fill(255);
                    saturated += 1;
                    continue;
                }
                let c = finish_pixel(k, &inp, x, true);
                for ch in 0..3 {
                    px[ch] = enc.encode(c[ch]);
                }
            }
            saturated
        }
        _ => {
            let lin = &mut lin[..3 * w];
            let saturated = finish_map_simd(isa, k, inp, lin);
            encode_rows(isa, enc, lin, &mut out[..3 * w]);
            saturated
        }
    }
}

/// The final step into linear RGB with `isa`; returns the row's saturated pixels.
pub(crate) fn finish_linear(isa: Isa, k: &FinishK, inp: FinishIn<'_>, out: &mut [f32]) -> u64 {
    // The same lane code serves as the reference: it has no approximation in it.
    finish_linear_simd(isa, k, inp, out)
}

multiversion! {
    /// `dst[i] = src[i * step]` (pass 1's compact sample rows).
    pub(crate) fn gather_every(src: &[f32], step: usize, dst: &mut [f32]) {
        if step == 2 {
            // The common case, written so that LLVM sees a stride-2 load (two vector loads and
            // a shuffle).
            for (d, pair) in dst.iter_mut().zip(src.chunks_exact(2)) {
                *d = pair[0];
            }
            if src.len() % 2 == 1 {
                if let (Some(d), Some(&v)) = (dst.get_mut(src.len() / 2), src.last()) {
                    *d = v;
                }
            }
        } else {
            for (d, &v) in dst.iter_mut().zip(src.iter().step_by(step.max(1))) {
                *d = v;
            }
        }
    }
}

multiversion! {
    /// `dst[i] = src[i * step]` for the mask bytes (see [`gather_every`]).
    pub(crate) fn gather_every_u8(src: &[u8], step: usize, dst: &mut [u8]) {
        if step == 2 {
            for (d, pair) in dst.iter_mut().zip(src.chunks_exact(2)) {
                *d = pair[0];
            }
            if src.len() % 2 == 1 {
                if let (Some(d), Some(&v)) = (dst.get_mut(src.len() / 2), src.last()) {
                    *d = v;
                }
            }
        } else {
            for (d, &v) in dst.iter_mut().zip(src.iter().step_by(step.max(1))) {
                *d = v;
            }
        }
    }
}

multiversion! {
    /// Adds the finite values of `log` (the others are `-inf`) to `stats`: minimum and
    /// maximum, and the sum in N lane-wise f32 partial sums per row (summed into the f64
    /// total per row; a row holds at most a few thousand values of magnitude below 40, so the
    /// partial sums lose under 1e-4 of a decade).
    pub(crate) fn row_stats(log: &[f32], stats: &mut super::tonemap::ToneStats) {
        let mut mn = [f32::INFINITY; N];
        let mut mx = [f32::NEG_INFINITY; N];
        let mut sum = [0.0f32; N];
        let mut count = [0u32; N];
        let mut blocks = log.chunks_exact(N);
        for b in &mut blocks {
            let b = lanes(b);
            for i in 0..N {
                let v = b[i];
                let ok = v > f32::NEG_INFINITY;
                let lo = if ok { v } else { f32::INFINITY };
                mn[i] = if lo < mn[i] { lo } else { mn[i] };
                mx[i] = if v > mx[i] { v } else { mx[i] };
                sum[i] += if ok { v } else { 0.0 };
                count[i] = count[i].wrapping_add(u32::from(ok));
            }
        }
        for (i, &v) in blocks.remainder().iter().enumerate() {
            let ok = v > f32::NEG_INFINITY;
            if ok {
                mn[i] = mn[i].min(v);
                mx[i] = mx[i].max(v);
                sum[i] += v;
                count[i] += 1;
            }
        }
        let mut row = super::tonemap::ToneStats::default();
        for i in 0..N {
            row.log_min = row.log_min.min(mn[i]);
            row.log_max = row.log_max.max(mx[i]);
            row.log_sum += f64::from(sum[i]);
            row.count += u64::from(count[i]);
        }
        stats.merge(&row);
    }
}
