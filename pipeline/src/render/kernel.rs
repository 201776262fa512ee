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
//!   saturation into one reciprocal. Both renderings take the goal's pupil (docs/model.md,
//!   "Pupil"), so the gain control and the rod term are computed once per pixel, where either
//!   rendering's rods see something;
//! - the lane loops are branch-free (selects compile to blends), with
//!   [`fastmath`] instead of libm (`exp2` by magic-number rounding and a degree-5 polynomial,
//!   `log2` by a division-free degree-8 polynomial on the mantissa, fused multiply-adds in the
//!   AVX2 and NEON copies); every reciprocal (`s-`'s two, the rod saturation, `post`) and the
//!   Purkinje gain control's `1 / sqrt` by the hardware estimates and a Newton step
//!   (`simd::Ops`) instead of the divider;
//! - the final step maps a row into planar linear rows, then encodes them with one table
//!   gather per 8 values ([`super::encode`]) and a byte shuffle into interleaved RGB; with
//!   AVX2 both in one loop (`finish_rgb8_avx2`: the codes go from registers to the bytes, the
//!   in-cube test on the channels' bits as unsigned integers), through the encoder's vector
//!   table (`Encoder::vector_parts`: a code is one clamp, one shift, the gather and one add,
//!   left in its lane's top byte, where one byte shuffle per channel picks it);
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
//!   multiplied;
//! - pass 2's AVX2 row (`avx2::row`) goes further: each block's sides are decided first,
//!   then a body compiled for those sides runs (const generics: goal cones above / taper,
//!   rods below / above / taper, the same for the current rendering, or none: 42 bodies), so
//!   no decision is left inside the lane code; the outputs go straight to the row buffers,
//!   the counters are per lane over the row, the helpers' constants are held as
//!   loop-invariant vectors (not re-broadcast at each use), and a row's last partial block
//!   is a whole block moved back to end at the row's end. Blocks where some `s+` fires run
//!   `avx2::block`. The sides come from one vector test (`avx2::Decide`: the block's least
//!   and largest Y and R against seven thresholds, one lane mask, a table to the body's
//!   index, one jump table). The bodies add to the row's counters themselves; blocks that
//!   have a saturated pixel, and the row's moved-back last block, take a second copy of the
//!   bodies out of the loop (`avx2::unclean`: zeroed counters, the saturation mask applied
//!   after the body by `avx2::masked`, the new lanes' counts returned). The `s-` tapers'
//!   thresholds are vectors built once per row (`avx2::Taper`); the rod terms take `r_eff
//!   p_c` (three products a pixel) and add onto the cone terms by multiply-adds. The same
//!   bits as `avx2::block` (`render/tests.rs` checks it): 57.5 -> 41 -> 28 -> 25
//!   instructions per pixel;
//! - with [`Isa::Avx512`], pass 2's rows run `avx512::full_row` (`kernel/avx512.rs`): the
//!   AVX2 row with a block as one 512-bit vector and lane-mask selects, the same bits (it
//!   keeps the AVX2 reciprocal estimates); the rows it does not take, and `s+` blocks, run
//!   the AVX2 code. Every other kernel here runs its AVX2 copy ([`Isa::without_avx512`]).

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

/// Everything the block kernel needs for one frame (built once per frame from [`Kernel`]).
/// The gain control and the rod term's constants are the frame's: both renderings take the
/// goal's pupil (docs/model.md, "Pupil"), so the kernels compute Eq. 27's `p_c` and the rod
/// luminance once per pixel; the renderings differ only in their thresholds.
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
    /// `k / 2` and `kl / 2` (exact): the AVX2 code's weights of `2 p_c`, which its Newton
    /// step gives one multiply sooner.
    kh: [[f32; 3]; 3],
    klh: [f32; 3],
    goal: Rendering,
    now: Option<Rendering>,
}

impl Frame {
    pub(crate) fn new(k: &Kernel) -> Frame {
        let p: &PurkinjeF32 = &k.purkinje;
        let rods = &k.rods;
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
        let km: [[f32; 3]; 3] = std::array::from_fn(|i| {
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
        Frame {
            mode: k.mode,
            cones: k.cones,
            inv_h: p.half_saturation.map_or(0.0, |h| 1.0 / h),
            exponent: p.exponent,
            sqrt: p.sqrt_path,
            ga: ga as f32,
            gk: p.kappa.map(|k| (ga * f64::from(k)) as f32),
            k: km,
            kl,
            kh: km.map(|r| r.map(|v| 0.5 * v)),
            klh: kl.map(|v| 0.5 * v),
            goal: k.goal,
            now: k.now,
        }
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

/// The scaling factors of one rendering for a block.
struct Terms {
    /// Whether some lane's `s+` is not 1 (else `sp` is all 1 and kappa = post).
    plus_active: bool,
    /// Whether the cone term is computed (false only in scotopic mode: then 0).
    cones: bool,
    /// Whether some lane's rods are above `t0` (else `s-` of R is 0 and the rod term is
    /// skipped).
    rods: bool,
    smc: [f32; N],
    sp: [f32; N],
    smr: [f32; N],
}

/// The scaling factors of one rendering `rd` for a block. (Built and returned by value: LLVM
/// keeps the arrays in registers; filling a caller's struct in place measured 13% more
/// instructions.)
#[inline(always)]
fn terms<O: Ops>(f: &Frame, rd: &Rendering, inp: &BlockIn<'_>, want_plus: bool) -> Terms {
    let mut t = Terms {
        plus_active: false,
        cones: f.mode != Mode::Scotopic,
        rods: false,
        smc: [0.0; N],
        sp: [1.0; N],
        smr: [0.0; N],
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
        t.rods = minus_block::<O>(&rd.rods, inp.r, &mut t.smr);
    }
    t
}

/// Eq. 27's `p_c` of a block (the frame's gain control, shared by both renderings) and the
/// rod luminance before `s-`, `r_eff * kl . p`.
#[inline(always)]
fn gain_block<O: Ops>(f: &Frame, c: &[[f32; N]; 3], reff: &[f32; N]) -> ([[f32; N]; 3], [f32; N]) {
    let mut p = [[0.0f32; N]; 3];
    // The exponent's test outside the channel loop, so that the loop unrolls.
    if f.sqrt {
        for ch in 0..3 {
            let (ga, gk) = (f.ga, f.gk[ch]);
            let p = &mut p[ch];
            for i in 0..N {
                p[i] = 1.0 + ga * c[ch][i] + gk * reff[i];
            }
            O::rsqrt(p);
        }
    } else {
        for ch in 0..3 {
            let (ga, gk) = (f.ga, f.gk[ch]);
            let p = &mut p[ch];
            for i in 0..N {
                p[i] = fastmath::powf_with::<O>(1.0 + ga * c[ch][i] + gk * reff[i], f.exponent);
            }
        }
    }
    let mut rod_lum = [0.0f32; N];
    for i in 0..N {
        rod_lum[i] = reff[i] * (f.kl[0] * p[0][i] + f.kl[1] * p[1][i] + f.kl[2] * p[2][i]);
    }
    (p, rod_lum)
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
    let g = terms::<O>(f, &f.goal, inp, FULL);
    // (No closures here: a closure is not inlined into the target-feature copies and would
    // be compiled for the baseline instruction set.)
    let t = match (&f.now, FULL) {
        (Some(rd), true) => Some(terms::<O>(f, rd, inp, true)),
        _ => None,
    };
    // The gain control once, where some rendering's rods see something (each rendering's
    // rod term is skipped, i.e. exactly 0, where its own do not).
    let (p, rod_lum) = if g.rods || t.as_ref().is_some_and(|t| t.rods) {
        gain_block::<O>(f, &c, &reff)
    } else {
        ([[0.0; N]; 3], [0.0; N])
    };
    for i in 0..N {
        let rod = if g.rods { rod_lum[i] * g.smr[i] } else { 0.0 };
        o.lum[i] = ycc[i] * g.smc[i] + rod;
    }
    if FULL {
        let cm = f.cones.m;
        let k = f.k;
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
                    let rod =
                        reff[i] * (k[ch][0] * p[0][i] + k[ch][1] * p[1][i] + k[ch][2] * p[2][i]);
                    out[i] += rod * g.smr[i];
                }
            }
        }
    }
    let now = match &t {
        Some(t) => {
            let mut lum_t = [0.0f32; N];
            for i in 0..N {
                let rod = if t.rods { rod_lum[i] * t.smr[i] } else { 0.0 };
                lum_t[i] = pos(ycc[i] * t.smc[i] + rod) * t.sp[i];
            }
            Some(lum_t)
        }
        None => None,
    };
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

// AVX-512 intrinsics and target features are stable since Rust 1.89 (the workspace's
// `rust-version`).
#[cfg(target_arch = "x86_64")]
pub(super) mod avx512;

/// [`block`] written with AVX2 and FMA intrinsics (the `Avx2` copies, default gain exponent):
/// the skips decided on all [`N`] lanes, then the whole pixel computed 8 lanes (one vector)
/// at a time, so that every intermediate stays in the 16 vector registers. The same
/// arithmetic as the generic code in the same order (fused where written `fma`); the
/// generic block spilled most of its 16-lane arrays and LLVM's SLP vectoriser split its
/// lane loops into 8 + 4 + 2 + 1 + 1-wide pieces.
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{fastmath, BlockIn, BlockOut, Frame, Mode, Rendering, ScaleF32, N};

    // The decisions read a block as two vectors.
    const _: () = assert!(N == 16);
    use std::arch::x86_64::*;

    type F = __m256;

    /// Where a block's lanes lie against a taper `(t0, t1)`.
    #[derive(Clone, Copy, PartialEq, Eq)]
    pub(super) enum Side {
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
            side_v(
                s,
                _mm256_loadu_ps(x.as_ptr()),
                _mm256_loadu_ps(x.as_ptr().add(8)),
            )
        }
    }

    /// Whether some lane of a block's `x` is at or above `t2`.
    #[inline(always)]
    fn any_plus(s: &ScaleF32, x: &[f32; N]) -> bool {
        // SAFETY: as in `side`.
        unsafe {
            any_plus_v(
                s,
                _mm256_loadu_ps(x.as_ptr()),
                _mm256_loadu_ps(x.as_ptr().add(8)),
            )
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
        fn of(f: &Frame, rd: &Rendering, inp: &BlockIn<'_>, want_plus: bool) -> Sides {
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

    /// The fixed constants of the helpers below as vectors. Built once per row with
    /// [`K::opaque`] in [`row`], they are loop-invariant values that LLVM keeps in registers
    /// or reads as memory operands; as plain constants it re-broadcast every one of them at
    /// each use (about 38 broadcasts per 8 pixels).
    #[derive(Clone, Copy)]
    pub(super) struct K {
        one: F,
        max: F,
        half: F,
        three: F,
        exp_lo: F,
        exp_hi: F,
        magic: F,
        exp_c: [F; 6],
        magic_bits: __m256i,
        bias: __m256i,
        exp_mask: __m256i,
        mant_mask: __m256i,
        one_bits: __m256i,
        sqrt2: F,
        log_p: [F; 8],
        neg_min_pos: F,
        forty: F,
        min_pos: F,
        inf: F,
        neg_inf: F,
        log10_2: F,
    }

    impl K {
        #[inline(always)]
        pub(super) unsafe fn new() -> K {
            unsafe {
                K {
                    one: sp(1.0),
                    max: sp(f32::MAX),
                    half: sp(0.5),
                    three: sp(3.0),
                    exp_lo: sp(-126.0),
                    exp_hi: sp(127.0),
                    magic: sp(fastmath::ROUND_MAGIC),
                    exp_c: fastmath::EXP2_C.map(|c| sp(c)),
                    magic_bits: _mm256_set1_epi32(fastmath::ROUND_MAGIC_BITS),
                    bias: _mm256_set1_epi32(127),
                    exp_mask: _mm256_set1_epi32(0xff),
                    mant_mask: _mm256_set1_epi32(0x007f_ffff),
                    one_bits: _mm256_set1_epi32(0x3f80_0000),
                    sqrt2: sp(std::f32::consts::SQRT_2),
                    log_p: fastmath::LOG2_P.map(|c| sp(c)),
                    neg_min_pos: sp(-f32::MIN_POSITIVE),
                    forty: sp(40.0 * std::f32::consts::LOG2_E),
                    min_pos: sp(f32::MIN_POSITIVE),
                    inf: sp(f32::INFINITY),
                    neg_inf: sp(f32::NEG_INFINITY),
                    log10_2: sp(std::f32::consts::LOG10_2),
                }
            }
        }

        /// [`K::new`] hidden from constant folding (see the type's docs).
        #[inline(always)]
        unsafe fn opaque() -> K {
            std::hint::black_box(unsafe { K::new() })
        }
    }

    /// `1 / x`: the estimate and one Newton step (as `simd::Avx2::rcp`).
    #[inline(always)]
    unsafe fn rcp(k: &K, v: F) -> F {
        unsafe {
            let r = _mm256_rcp_ps(v);
            let e = _mm256_fnmadd_ps(v, r, k.one);
            _mm256_fmadd_ps(r, e, r)
        }
    }

    /// `2 / sqrt(x)`: the estimate and one Newton step as `y (3 - x y^2)` (`simd::Avx2::rsqrt`
    /// without its halving multiply; the callers' weights hold the 1/2, [`Frame::kh`]).
    #[inline(always)]
    unsafe fn rsqrt2(k: &K, x: F) -> F {
        unsafe {
            let v = _mm256_min_ps(x, k.max);
            let y = _mm256_rsqrt_ps(v);
            let t = _mm256_fnmadd_ps(_mm256_mul_ps(v, y), y, k.three);
            _mm256_mul_ps(y, t)
        }
    }

    /// `fastmath::exp2_with` on 8 lanes.
    #[inline(always)]
    unsafe fn exp2(k: &K, x: F) -> F {
        // max/min return their second operand on NaN: NaN counts as -126 (the max again in
        // `exp2_below` changes nothing).
        unsafe { exp2_below(k, _mm256_min_ps(_mm256_max_ps(x, k.exp_lo), k.exp_hi)) }
    }

    /// [`exp2`] of `x` at most 127 (no upper clamp).
    #[inline(always)]
    unsafe fn exp2_below(k: &K, x: F) -> F {
        unsafe {
            // max returns its second operand on NaN: NaN counts as -126.
            let x = _mm256_max_ps(x, k.exp_lo);
            let big = _mm256_add_ps(x, k.magic);
            let n = _mm256_sub_ps(big, k.magic);
            let f = _mm256_sub_ps(x, n);
            let mut p = k.exp_c[5];
            for j in (0..5).rev() {
                p = _mm256_fmadd_ps(p, f, k.exp_c[j]);
            }
            let e = _mm256_add_epi32(
                _mm256_sub_epi32(_mm256_castps_si256(big), k.magic_bits),
                k.bias,
            );
            _mm256_mul_ps(p, _mm256_castsi256_ps(_mm256_slli_epi32::<23>(e)))
        }
    }

    /// `fastmath::log2_with` on 8 lanes (positive normal inputs).
    #[inline(always)]
    unsafe fn log2(k: &K, x: F) -> F {
        unsafe {
            let bits = _mm256_castps_si256(x);
            let e = _mm256_sub_epi32(
                _mm256_and_si256(_mm256_srli_epi32::<23>(bits), k.exp_mask),
                k.bias,
            );
            let m = _mm256_castsi256_ps(_mm256_or_si256(
                _mm256_and_si256(bits, k.mant_mask),
                k.one_bits,
            ));
            let big = _mm256_cmp_ps::<_CMP_GT_OQ>(m, k.sqrt2);
            let m = _mm256_blendv_ps(m, _mm256_mul_ps(k.half, m), big);
            // big is all ones (-1) where the exponent grows by one.
            let e = _mm256_sub_epi32(e, _mm256_castps_si256(big));
            let t = _mm256_sub_ps(m, k.one);
            let mut p = k.log_p[7];
            for j in (0..7).rev() {
                p = _mm256_fmadd_ps(p, t, k.log_p[j]);
            }
            _mm256_fmadd_ps(t, p, _mm256_cvtepi32_ps(e))
        }
    }

    /// One `s-` taper's thresholds and weight as vectors: built once per row by [`row`]
    /// (hidden from constant folding, so the bodies read them as memory operands instead
    /// of broadcasting them, and the weight's product, in every block).
    #[derive(Clone, Copy)]
    pub(super) struct Taper {
        t0: F,
        t1: F,
        /// `w log2(e)`.
        wl: F,
    }

    impl Taper {
        #[inline(always)]
        pub(super) unsafe fn of(s: &ScaleF32) -> Taper {
            unsafe {
                Taper {
                    t0: sp(s.t0),
                    t1: sp(s.t1),
                    wl: sp(s.w * std::f32::consts::LOG2_E),
                }
            }
        }
    }

    /// `s-` of one vector of a block on `side` (the generic `minus_block`'s arithmetic).
    #[inline(always)]
    unsafe fn minus(k: &K, s: &ScaleF32, side: Side, x: F) -> F {
        unsafe { minus_t(k, &Taper::of(s), side, x) }
    }

    /// [`minus`] with the taper's vectors.
    #[inline(always)]
    unsafe fn minus_t(k: &K, s: &Taper, side: Side, x: F) -> F {
        unsafe {
            match side {
                Side::Below => return _mm256_setzero_ps(),
                Side::Above => return k.one,
                Side::Taper => {}
            }
            let a = _mm256_sub_ps(x, s.t0);
            let b = _mm256_sub_ps(x, s.t1);
            // z in base 2 (log2(e) z, log2(e) taken into w) against the cap of 40 in base e.
            let q = _mm256_mul_ps(s.wl, _mm256_add_ps(a, b));
            // min returns its second operand on NaN: -MIN_POSITIVE, as the select.
            let d = rcp(k, _mm256_min_ps(_mm256_mul_ps(a, b), k.neg_min_pos));
            let z = _mm256_mul_ps(q, d);
            let zc = _mm256_min_ps(z, k.forty);
            let e = rcp(k, _mm256_add_ps(exp2_below(k, zc), k.one));
            let v = _mm256_and_ps(_mm256_cmp_ps::<_CMP_LT_OQ>(z, k.forty), e);
            let v = _mm256_and_ps(_mm256_cmp_ps::<_CMP_GT_OQ>(x, s.t0), v);
            _mm256_blendv_ps(v, k.one, _mm256_cmp_ps::<_CMP_GE_OQ>(x, s.t1))
        }
    }

    /// `s+` of one vector (1 when the block has no lane at or above `t2`).
    #[inline(always)]
    unsafe fn plus(k: &K, s: &ScaleF32, active: bool, x: F) -> F {
        unsafe {
            if !active {
                return k.one;
            }
            let u = _mm256_mul_ps(_mm256_max_ps(x, sp(s.t2)), sp(s.inv_t2));
            let base = _mm256_add_ps(_mm256_sub_ps(u, k.one), sp(s.c));
            let pw = exp2(k, _mm256_mul_ps(sp(s.alpha1), log2(k, base)));
            let v = _mm256_div_ps(_mm256_sub_ps(_mm256_add_ps(k.one, pw), sp(s.c_pow)), u);
            _mm256_blendv_ps(k.one, v, _mm256_cmp_ps::<_CMP_GE_OQ>(x, sp(s.t2)))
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

    /// Twice Eq. 27's `p_c` (exponent -0.5; the frame's gain control, both renderings'),
    /// for the halved weights `kh`, `klh`.
    #[inline(always)]
    unsafe fn gain(k: &K, f: &Frame, c: &[F; 3], reff: F) -> [F; 3] {
        unsafe {
            let mut p = [_mm256_setzero_ps(); 3];
            for ch in 0..3 {
                let b = _mm256_fmadd_ps(sp(f.ga), c[ch], k.one);
                p[ch] = rsqrt2(k, _mm256_fmadd_ps(sp(f.gk[ch]), reff, b));
            }
            p
        }
    }

    /// `r_eff p` per cone class: the rod terms' inputs (each a dot product of these, so
    /// that `r_eff` is multiplied in three times per pixel, not once per output).
    #[inline(always)]
    unsafe fn times_reff(p: &[F; 3], reff: F) -> [F; 3] {
        unsafe {
            [
                _mm256_mul_ps(reff, p[0]),
                _mm256_mul_ps(reff, p[1]),
                _mm256_mul_ps(reff, p[2]),
            ]
        }
    }

    /// The rod terms' inputs of the RGB outputs, `s r_eff p` per cone class for `s` an `s-`
    /// of a block on `side` (`rp` is `r_eff p`): where `s` is 1, `rp` itself, which is also
    /// what the product gives there (`1 r_eff` is `r_eff`), so each output's rod term is a
    /// chain of multiply-adds onto its cone term ([`rods_add`]) on every side alike.
    #[inline(always)]
    unsafe fn rods_in(p: &[F; 3], reff: F, rp: &[F; 3], s: F, side: Side) -> [F; 3] {
        unsafe {
            if side == Side::Taper {
                times_reff(p, _mm256_mul_ps(s, reff))
            } else {
                *rp
            }
        }
    }

    /// `acc + w . srp` ([`rods_in`]'s inputs) as three multiply-adds.
    #[inline(always)]
    unsafe fn rods_add(w: &[f32; 3], srp: &[F; 3], acc: F) -> F {
        unsafe {
            let a = _mm256_fmadd_ps(sp(w[0]), srp[0], acc);
            let a = _mm256_fmadd_ps(sp(w[1]), srp[1], a);
            _mm256_fmadd_ps(sp(w[2]), srp[2], a)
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
        let seen = goal.rods_seen() || now.is_some_and(|(_, sn)| sn.rods_seen());
        let unmasked = super::no_mask(inp.mask);
        let cones = f.mode != Mode::Scotopic;
        // SAFETY (whole block): loads and stores at h * 8 .. h * 8 + 8 <= N of N-lane arrays;
        // the intrinsics need AVX2 and FMA (the caller's contract).
        unsafe {
            let k = &K::new();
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
                let den = _mm256_min_ps(_mm256_fmadd_ps(rr, sp(f.inv_h), k.one), k.max);
                let reff = _mm256_mul_ps(rr, rcp(k, den));
                let ycc = if cones {
                    dot3(&f.cones.y, l, m, s)
                } else {
                    zero
                };
                let smc = minus(k, &f.goal.cones, goal.cones, y);
                let smr = minus(k, &f.goal.rods, goal.rods, r);
                let spl = plus(k, &f.goal.cones, goal.plus, y);
                // The gain control once, where some rendering's rods see something.
                let (pg, rp, rl) = if seen {
                    let pg = gain(k, f, &c, reff);
                    let rp = times_reff(&pg, reff);
                    let rl = dot3(&f.klh, rp[0], rp[1], rp[2]);
                    (pg, rp, rl)
                } else {
                    ([zero; 3], [zero; 3], zero)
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
                    _mm256_cmp_ps::<_CMP_GE_OQ>(lum, k.min_pos),
                    _mm256_cmp_ps::<_CMP_LT_OQ>(lum, k.inf),
                );
                let lg = _mm256_mul_ps(log2(k, _mm256_max_ps(lum, k.min_pos)), k.log10_2);
                let log = _mm256_blendv_ps(k.neg_inf, lg, valid);
                _mm256_storeu_ps(o.log.as_mut_ptr().add(off), log);
                if !FULL {
                    continue;
                }
                let cm = f.cones.m;
                let km = f.kh;
                let srp = rods_in(&pg, reff, &rp, smr, goal.rods);
                for ch in 0..3 {
                    let mut out = if cones {
                        times(dot3(&cm[ch], l, m, s), smc, goal.cones)
                    } else {
                        zero
                    };
                    if goal.rods_seen() {
                        out = rods_add(&km[ch], &srp, out);
                    }
                    _mm256_storeu_ps(o.rgb[ch].as_mut_ptr().add(off), _mm256_and_ps(keep, out));
                }
                let visible = _mm256_cmp_ps::<_CMP_GT_OQ>(lum, zero);
                // log > -inf exactly where valid (lg is finite there).
                let counted = valid;
                let (post, kappa) = match now {
                    Some((rd, sn)) => {
                        let smc_t = minus(k, &rd.cones, sn.cones, y);
                        let smr_t = minus(k, &rd.rods, sn.rods, r);
                        let sp_t = plus(k, &rd.cones, sn.plus, y);
                        let lum_t = times_add(rl, smr_t, sn.rods, times(ycc, smc_t, sn.cones));
                        let num = _mm256_max_ps(lum_t, zero);
                        // s+ is exactly 1 where the block has no lane at t2.
                        let num = if sn.plus {
                            _mm256_mul_ps(num, sp_t)
                        } else {
                            num
                        };
                        let inv = rcp(k, _mm256_max_ps(lum, k.min_pos));
                        let post = _mm256_and_ps(visible, _mm256_mul_ps(num, inv));
                        let kappa = if goal.plus {
                            _mm256_div_ps(post, spl)
                        } else {
                            post
                        };
                        (post, _mm256_and_ps(counted, kappa))
                    }
                    None => (_mm256_and_ps(visible, spl), _mm256_and_ps(counted, k.one)),
                };
                _mm256_storeu_ps(o.post.as_mut_ptr().add(off), post);
                _mm256_storeu_ps(o.kappa.as_mut_ptr().add(off), kappa);
            }
        }
    }
    /// Side codes of the specialised bodies ([`row`]): every lane at or below `t0` (rods
    /// only: the rod term and its gain control skipped), every lane at or above `t1` (the
    /// taper skipped as exactly 1), or the taper computed.
    pub(super) const B: u8 = 0;
    pub(super) const A: u8 = 1;
    pub(super) const T: u8 = 2;

    /// The [`Side`] of a const side code.
    #[inline(always)]
    pub(super) const fn side_of(code: u8) -> Side {
        match code {
            B => Side::Below,
            A => Side::Above,
            _ => Side::Taper,
        }
    }

    /// [`side`] of two vectors.
    #[inline(always)]
    unsafe fn side_v(s: &ScaleF32, x0: F, x1: F) -> Side {
        unsafe {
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

    /// Whether some lane of two vectors is at or above `t2`.
    #[inline(always)]
    unsafe fn any_plus_v(s: &ScaleF32, x0: F, x1: F) -> bool {
        unsafe {
            let t2 = sp(s.t2);
            let ge = _mm256_or_ps(
                _mm256_cmp_ps::<_CMP_GE_OQ>(x0, t2),
                _mm256_cmp_ps::<_CMP_GE_OQ>(x1, t2),
            );
            _mm256_movemask_ps(ge) != 0
        }
    }

    /// The block decisions of [`row`] as one vector test: the least and largest Y and R of a
    /// block (two min / max pairs on the channels held at 0 or above, then a reduction of
    /// the four vectors to `[max Y, -min Y, max R, -min R]`), one compare of the lanes
    /// picked from those against seven thresholds, one lane mask: 25 instructions where ten
    /// compare-and-test pairs and a branch tree took about 100 per block. The same sides as
    /// [`side_v`] and [`any_plus_v`] (strict `>` as `>=` the next float up; NaN and
    /// negative lanes held at 0 lie below every threshold, which [`Decide::new`] checks are
    /// positive).
    pub(super) struct Decide {
        /// The lanes of the reduced vector each threshold is compared with.
        pub(super) pick: __m256i,
        pub(super) thr: F,
        sign: F,
        /// Body index per lane mask ([`BODY_NOW`] or [`BODY_ADAPTED`]).
        pub(super) table: &'static [u8; 256],
    }

    /// Mask bits of [`Decide`]: some lane of either rendering at or above its cone `t2`
    /// (`s+`: the block goes to [`fallback`]), then not every lane above the goal's and the
    /// current cone `t1` (the taper), then per rods (goal, current) not every lane above
    /// `t1` and some lane above `t0`.
    const PLUS: usize = 1;

    /// The body index of a lane mask: `(gc * 3 + gr) * 7 + n` with the cone side `gc` (0
    /// above, 1 taper), the rod side code `gr` ([`B`], [`A`], [`T`]) and `n` 0 without a
    /// current rendering, else `1 + 3 nc + nr` likewise; [`FALLBACK`] where `s+` fires.
    const fn body_index(mask: usize, now: bool) -> u8 {
        const fn rods(bits: usize) -> usize {
            if bits & 1 == 0 {
                A as usize
            } else if bits & 2 == 0 {
                B as usize
            } else {
                T as usize
            }
        }
        if mask & PLUS != 0 {
            return FALLBACK;
        }
        let gc = (mask >> 1) & 1;
        let n = if now {
            1 + 3 * ((mask >> 2) & 1) + rods(mask >> 5)
        } else {
            0
        };
        ((gc * 3 + rods(mask >> 3)) * 7 + n) as u8
    }

    /// The body index of a block whose `s+` fires.
    pub(super) const FALLBACK: u8 = 42;

    /// Body index per lane mask; the eighth bit (NaN threshold) never set, kept so that a
    /// mask indexes the table as it is.
    const fn body_table(now: bool) -> [u8; 256] {
        let mut t = [0u8; 256];
        let mut i = 0;
        while i < 256 {
            t[i] = body_index(i & 127, now);
            i += 1;
        }
        t
    }
    static BODY_NOW: [u8; 256] = body_table(true);
    static BODY_ADAPTED: [u8; 256] = body_table(false);
    // `dispatch`'s SAFETY: every entry of both tables is a body index, checked when compiling.
    const _: () = {
        let (a, b) = (body_table(true), body_table(false));
        let mut i = 0;
        while i < 256 {
            assert!(a[i] <= FALLBACK && b[i] <= FALLBACK);
            i += 1;
        }
    };

    /// The least f32 above `v` (finite `v`; `f32::next_up` is newer than the crate's MSRV).
    #[inline(always)]
    fn next_up(v: f32) -> f32 {
        let b = v.to_bits();
        if v == 0.0 {
            f32::from_bits(1)
        } else if v > 0.0 {
            f32::from_bits(b + 1)
        } else {
            f32::from_bits(b - 1)
        }
    }

    impl Decide {
        /// The frame's thresholds; `None` where the vector test would not give the sides of
        /// [`side_v`] (a threshold not positive and finite, or a cone taper of no width,
        /// whose blocks below `t0` go to [`fallback`]): the row then runs [`block`].
        #[inline(always)]
        pub(super) unsafe fn new(f: &Frame) -> Option<Decide> {
            let ok = |s: &ScaleF32| {
                s.t0 >= 0.0 && s.t0 < s.t1 && s.t1.is_finite() && s.t2 > 0.0 && s.t2.is_finite()
            };
            let rods_ok = |s: &ScaleF32| s.t0 >= 0.0 && s.t1 > 0.0 && s.t1.is_finite();
            let g = &f.goal;
            if !(ok(&g.cones) && rods_ok(&g.rods)) {
                return None;
            }
            // (x > t) is (x >= next_up(t)) for every non-NaN x; `-min >= next_up(-t1)` is
            // `min < t1`. NaN thresholds never hold (no current rendering).
            let (plus, nc1, nr1, nr0) = match &f.now {
                Some(n) => {
                    if !(ok(&n.cones) && rods_ok(&n.rods)) {
                        return None;
                    }
                    (
                        g.cones.t2.min(n.cones.t2),
                        next_up(-n.cones.t1),
                        next_up(-n.rods.t1),
                        next_up(n.rods.t0),
                    )
                }
                None => (g.cones.t2, f32::NAN, f32::NAN, f32::NAN),
            };
            // SAFETY: plain AVX register set-up (the caller's contract: AVX2).
            unsafe {
                Some(Decide {
                    pick: _mm256_setr_epi32(0, 1, 1, 3, 2, 3, 2, 0),
                    thr: _mm256_setr_ps(
                        plus,
                        next_up(-g.cones.t1),
                        nc1,
                        next_up(-g.rods.t1),
                        next_up(g.rods.t0),
                        nr1,
                        nr0,
                        f32::NAN,
                    ),
                    sign: _mm256_set1_ps(-0.0),
                    table: if f.now.is_some() {
                        &BODY_NOW
                    } else {
                        &BODY_ADAPTED
                    },
                })
            }
        }

        /// The body index of the block of Y `ys` and R `r`.
        #[inline(always)]
        unsafe fn body(&self, ys: [F; 2], r: [F; 2]) -> u8 {
            unsafe {
                let zero = _mm256_setzero_ps();
                // max returns its second operand on NaN: NaN to 0.
                let (y0, y1) = (_mm256_max_ps(ys[0], zero), _mm256_max_ps(ys[1], zero));
                let (r0, r1) = (_mm256_max_ps(r[0], zero), _mm256_max_ps(r[1], zero));
                let a = _mm256_max_ps(y0, y1);
                let b = _mm256_xor_ps(_mm256_min_ps(y0, y1), self.sign);
                let c = _mm256_max_ps(r0, r1);
                let d = _mm256_xor_ps(_mm256_min_ps(r0, r1), self.sign);
                // (a, b) and (c, d) pairwise, then the four of each 128-bit lane, then both.
                let ab = _mm256_max_ps(_mm256_unpacklo_ps(a, b), _mm256_unpackhi_ps(a, b));
                let cd = _mm256_max_ps(_mm256_unpacklo_ps(c, d), _mm256_unpackhi_ps(c, d));
                let (abd, cdd) = (_mm256_castps_pd(ab), _mm256_castps_pd(cd));
                let u = _mm256_max_ps(
                    _mm256_castpd_ps(_mm256_unpacklo_pd(abd, cdd)),
                    _mm256_castpd_ps(_mm256_unpackhi_pd(abd, cdd)),
                );
                let v = _mm256_max_ps(u, _mm256_permute2f128_ps::<1>(u, u));
                let lanes = _mm256_permutevar8x32_ps(v, self.pick);
                let m = _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_GE_OQ>(lanes, self.thr));
                // (8 mask bits: the table has 256 entries, so no index mask or bound check.)
                self.table[m as u8 as usize]
            }
        }
    }

    /// One row's pointers for [`row`] (all checked at least `w` long).
    pub(super) struct RowPtr {
        pub(super) l: *const f32,
        pub(super) m: *const f32,
        pub(super) s: *const f32,
        pub(super) r: *const f32,
        /// The Y row, or null with `yw` (Y from L and M).
        pub(super) y: *const f32,
        pub(super) yw: [f32; 2],
        pub(super) mask: *const u8,
        pub(super) rgb: [*mut f32; 3],
        pub(super) lum: *mut f32,
        pub(super) log: *mut f32,
        pub(super) post: *mut f32,
        /// The `s-` tapers of the goal's cones and rods, then the current rendering's (the
        /// goal's again without one).
        pub(super) tapers: [Taper; 4],
    }

    /// What a block adds to the row's per-lane counters: kappa, and -1 per counted lane.
    type Acc = ([F; 2], [__m256i; 2]);

    /// Pass 2's full blocks of one row, each by a body compiled for its block's sides (so
    /// that no decision is left inside the lane code and the intermediates stay in
    /// registers); blocks whose `s+` fires take [`block`]. The same numbers as [`block`] bit
    /// for bit (the same operations: a cone block below `t0` computes the taper, which is
    /// exactly the skip's 0). Adds to the per-lane counters `visible` and `kappa` as
    /// `FullStore` does; returns the first pixel not done: `w`, or 0 for rows shorter than a
    /// block, modes other than `Mode::Full` and thresholds [`Decide`] cannot take (nothing
    /// done).
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA.
    #[inline(always)]
    pub(super) unsafe fn row(
        f: &Frame,
        inp: &super::RowIn<'_>,
        out: &mut super::RowOut<'_>,
        visible: &mut [u32; N],
        kappa: &mut [f32; N],
    ) -> usize {
        let w = inp.mask.len();
        let [l, m, s, r, y] = inp.lmsry;
        let fits = [l, m, s, r].iter().all(|p| p.len() >= w)
            && (inp.yw.is_some() || y.len() >= w)
            && out.rgb.iter().all(|p| p.len() >= w)
            && out.lum.len() >= w
            && out.log.len() >= w
            && out.post.len() >= w;
        if f.mode != Mode::Full || !fits || w < N {
            return 0;
        }
        // SAFETY: the caller's contract (AVX2).
        let Some(dec) = (unsafe { Decide::new(f) }) else {
            return 0;
        };
        // The current rendering of the `NOW` bodies (the goal stands in for the others).
        let n = f.now.as_ref().unwrap_or(&f.goal);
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
            // SAFETY: plain AVX register set-up (the caller's contract: AVX2).
            tapers: std::hint::black_box(unsafe {
                [
                    Taper::of(&f.goal.cones),
                    Taper::of(&f.goal.rods),
                    Taper::of(&n.cones),
                    Taper::of(&n.rods),
                ]
            }),
        };
        // SAFETY (whole loop): every access is at x..x + N <= w of rows at least w long.
        unsafe {
            let k = &K::opaque();
            // The kappa sums, and minus the counted lanes (the bodies add their -1 lanes).
            let mut acc: Acc = (
                [
                    _mm256_loadu_ps(kappa.as_ptr()),
                    _mm256_loadu_ps(kappa.as_ptr().add(8)),
                ],
                [
                    _mm256_sub_epi32(
                        _mm256_setzero_si256(),
                        _mm256_loadu_si256(visible.as_ptr() as *const __m256i),
                    ),
                    _mm256_sub_epi32(
                        _mm256_setzero_si256(),
                        _mm256_loadu_si256(visible.as_ptr().add(8) as *const __m256i),
                    ),
                ],
            );
            // Blocks at 0, N, 2N, ... while a whole one fits (no skipped lanes to test per
            // block), then the last one (when w is not a multiple of N) moved back to end at
            // w: its first lanes are computed again, the same values stored again, and left
            // out of the counters (`unclean`).
            let full = w - w % N;
            let mut x = 0;
            while x < full {
                let (ys, i, mb) = prepare(&dec, &p, x);
                // Nearly every block: no saturated pixel, and the body adds to the row's
                // counters itself; the others take `unclean` (a second copy of the bodies, out
                // of the loop).
                if _mm_testz_si128(mb, mb) != 0 {
                    dispatch(k, f, &p, x, ys, i, &mut acc);
                } else {
                    let (kap, cnt) = unclean(k, f, &p, x, ys, i, mb, 0);
                    for h in 0..2 {
                        acc.0[h] = _mm256_add_ps(acc.0[h], kap[h]);
                        acc.1[h] = _mm256_add_epi32(acc.1[h], cnt[h]);
                    }
                }
                x += N;
            }
            if full < w {
                let x = w - N;
                let (ys, i, mb) = prepare(&dec, &p, x);
                let (kap, cnt) = unclean(k, f, &p, x, ys, i, mb, full - x);
                for h in 0..2 {
                    acc.0[h] = _mm256_add_ps(acc.0[h], kap[h]);
                    acc.1[h] = _mm256_add_epi32(acc.1[h], cnt[h]);
                }
            }
            let zi = _mm256_setzero_si256();
            _mm256_storeu_ps(kappa.as_mut_ptr(), acc.0[0]);
            _mm256_storeu_ps(kappa.as_mut_ptr().add(8), acc.0[1]);
            let va = [
                _mm256_sub_epi32(zi, acc.1[0]),
                _mm256_sub_epi32(zi, acc.1[1]),
            ];
            _mm256_storeu_si256(visible.as_mut_ptr() as *mut __m256i, va[0]);
            _mm256_storeu_si256(visible.as_mut_ptr().add(8) as *mut __m256i, va[1]);
            w
        }
    }

    /// The Y of the block at `x` (read, or from L and M), its body index ([`Decide::body`])
    /// and its saturation mask bytes.
    #[inline(always)]
    unsafe fn prepare(dec: &Decide, p: &RowPtr, x: usize) -> ([F; 2], u8, __m128i) {
        // SAFETY: as in `row` (x + N <= w).
        unsafe {
            let (r0, r1) = (_mm256_loadu_ps(p.r.add(x)), _mm256_loadu_ps(p.r.add(x + 8)));
            let ys = if p.y.is_null() {
                let (a, b) = (sp(p.yw[0]), sp(p.yw[1]));
                [
                    _mm256_add_ps(
                        _mm256_mul_ps(a, _mm256_loadu_ps(p.l.add(x))),
                        _mm256_mul_ps(b, _mm256_loadu_ps(p.m.add(x))),
                    ),
                    _mm256_add_ps(
                        _mm256_mul_ps(a, _mm256_loadu_ps(p.l.add(x + 8))),
                        _mm256_mul_ps(b, _mm256_loadu_ps(p.m.add(x + 8))),
                    ),
                ]
            } else {
                [_mm256_loadu_ps(p.y.add(x)), _mm256_loadu_ps(p.y.add(x + 8))]
            };
            let i = dec.body(ys, [r0, r1]);
            (ys, i, _mm_loadu_si128(p.mask.add(x) as *const __m128i))
        }
    }

    /// A block of [`row`] with a saturated pixel or lanes a block before it counted (the
    /// row's last, moved back by `skip` lanes): its body adds to zeroed counters (0 + v is
    /// v), then the saturated lanes are set ([`masked`]) and the counters of the new lanes
    /// returned.
    #[inline(never)]
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn unclean(
        k: &K,
        f: &Frame,
        p: &RowPtr,
        x: usize,
        ys: [F; 2],
        i: u8,
        mb: __m128i,
        skip: usize,
    ) -> Acc {
        // SAFETY: as in `row`.
        unsafe {
            let mut part: Acc = ([_mm256_setzero_ps(); 2], [_mm256_setzero_si256(); 2]);
            dispatch(k, f, p, x, ys, i, &mut part);
            let (kap, cnt) = masked(k, p, x, mb, part);
            let first = _mm256_set1_epi32(skip as i32 - 1);
            let mut out = part;
            for h in 0..2 {
                let lane = _mm256_add_epi32(
                    _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
                    _mm256_set1_epi32(8 * h as i32),
                );
                let new = _mm256_cmpgt_epi32(lane, first);
                out.0[h] = _mm256_and_ps(kap[h], _mm256_castsi256_ps(new));
                out.1[h] = _mm256_and_si256(cnt[h], new);
            }
            out
        }
    }

    /// A block by [`block`] (some lane's `s+` fires, or a cone taper that the bodies do not
    /// take), stored into the row.
    #[inline(never)]
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn fallback(f: &Frame, p: &RowPtr, x: usize, ys: [F; 2]) -> Acc {
        // SAFETY: as in `row`.
        unsafe {
            let [mut l, mut m, mut s, mut r] = [[0.0f32; N]; 4];
            for (a, q) in [(&mut l, p.l), (&mut m, p.m), (&mut s, p.s), (&mut r, p.r)] {
                std::ptr::copy_nonoverlapping(q.add(x), a.as_mut_ptr(), N);
            }
            let mut y = [0.0f32; N];
            _mm256_storeu_ps(y.as_mut_ptr(), ys[0]);
            _mm256_storeu_ps(y.as_mut_ptr().add(8), ys[1]);
            let mut mask = [0u8; N];
            std::ptr::copy_nonoverlapping(p.mask.add(x), mask.as_mut_ptr(), N);
            let mut o = BlockOut::new();
            block::<true>(
                f,
                &BlockIn {
                    l: &l,
                    m: &m,
                    s: &s,
                    r: &r,
                    y: &y,
                    mask: &mask,
                },
                &mut o,
            );
            for ch in 0..3 {
                std::ptr::copy_nonoverlapping(o.rgb[ch].as_ptr(), p.rgb[ch].add(x), N);
            }
            std::ptr::copy_nonoverlapping(o.lum.as_ptr(), p.lum.add(x), N);
            std::ptr::copy_nonoverlapping(o.log.as_ptr(), p.log.add(x), N);
            std::ptr::copy_nonoverlapping(o.post.as_ptr(), p.post.add(x), N);
            let mut acc: Acc = ([_mm256_setzero_ps(); 2], [_mm256_setzero_si256(); 2]);
            for h in 0..2 {
                let lg = _mm256_loadu_ps(o.log.as_ptr().add(8 * h));
                acc.0[h] = _mm256_loadu_ps(o.kappa.as_ptr().add(8 * h));
                acc.1[h] =
                    _mm256_castps_si256(_mm256_cmp_ps::<_CMP_GT_OQ>(lg, sp(f32::NEG_INFINITY)));
            }
            acc
        }
    }

    /// The saturated lanes (mask bytes `mb`) of a block that a body stored: what [`block`]
    /// gives them (lum, RGB and post 0, log `-inf`, not counted), written over the body's
    /// values, instead of the lane masks in every body; nothing where no byte is set (a
    /// row's last block, in [`unclean`], usually).
    #[inline(always)]
    unsafe fn masked(k: &K, p: &RowPtr, x: usize, mb: __m128i, mut acc: Acc) -> Acc {
        unsafe {
            if _mm_testz_si128(mb, mb) != 0 {
                return acc;
            }
            let bytes = [mb, _mm_srli_si128::<8>(mb)];
            for h in 0..2 {
                let off = x + 8 * h;
                let keep = _mm256_castsi256_ps(_mm256_cmpeq_epi32(
                    _mm256_cvtepu8_epi32(bytes[h]),
                    _mm256_setzero_si256(),
                ));
                for q in [p.lum, p.rgb[0], p.rgb[1], p.rgb[2], p.post] {
                    _mm256_storeu_ps(q.add(off), _mm256_and_ps(keep, _mm256_loadu_ps(q.add(off))));
                }
                let lg = _mm256_loadu_ps(p.log.add(off));
                _mm256_storeu_ps(p.log.add(off), _mm256_blendv_ps(k.neg_inf, lg, keep));
                acc.0[h] = _mm256_and_ps(keep, acc.0[h]);
                acc.1[h] = _mm256_and_si256(_mm256_castps_si256(keep), acc.1[h]);
            }
            acc
        }
    }

    /// The body of index `i` ([`body_index`]; 0..42) on the block at `x`: one jump table.
    #[inline(always)]
    unsafe fn dispatch(k: &K, f: &Frame, p: &RowPtr, x: usize, ys: [F; 2], i: u8, acc: &mut Acc) {
        unsafe {
            if i > FALLBACK {
                // SAFETY: the body tables hold 0..=FALLBACK only (asserted at compile time
                // below them), so no range check is needed before the jump table.
                std::hint::unreachable_unchecked();
            }
            match i {
                0 => body::<A, B, false, A, A>(k, f, p, x, ys, acc),
                1 => body::<A, B, true, A, B>(k, f, p, x, ys, acc),
                2 => body::<A, B, true, A, A>(k, f, p, x, ys, acc),
                3 => body::<A, B, true, A, T>(k, f, p, x, ys, acc),
                4 => body::<A, B, true, T, B>(k, f, p, x, ys, acc),
                5 => body::<A, B, true, T, A>(k, f, p, x, ys, acc),
                6 => body::<A, B, true, T, T>(k, f, p, x, ys, acc),
                7 => body::<A, A, false, A, A>(k, f, p, x, ys, acc),
                8 => body::<A, A, true, A, B>(k, f, p, x, ys, acc),
                9 => body::<A, A, true, A, A>(k, f, p, x, ys, acc),
                10 => body::<A, A, true, A, T>(k, f, p, x, ys, acc),
                11 => body::<A, A, true, T, B>(k, f, p, x, ys, acc),
                12 => body::<A, A, true, T, A>(k, f, p, x, ys, acc),
                13 => body::<A, A, true, T, T>(k, f, p, x, ys, acc),
                14 => body::<A, T, false, A, A>(k, f, p, x, ys, acc),
                15 => body::<A, T, true, A, B>(k, f, p, x, ys, acc),
                16 => body::<A, T, true, A, A>(k, f, p, x, ys, acc),
                17 => body::<A, T, true, A, T>(k, f, p, x, ys, acc),
                18 => body::<A, T, true, T, B>(k, f, p, x, ys, acc),
                19 => body::<A, T, true, T, A>(k, f, p, x, ys, acc),
                20 => body::<A, T, true, T, T>(k, f, p, x, ys, acc),
                21 => body::<T, B, false, A, A>(k, f, p, x, ys, acc),
                22 => body::<T, B, true, A, B>(k, f, p, x, ys, acc),
                23 => body::<T, B, true, A, A>(k, f, p, x, ys, acc),
                24 => body::<T, B, true, A, T>(k, f, p, x, ys, acc),
                25 => body::<T, B, true, T, B>(k, f, p, x, ys, acc),
                26 => body::<T, B, true, T, A>(k, f, p, x, ys, acc),
                27 => body::<T, B, true, T, T>(k, f, p, x, ys, acc),
                28 => body::<T, A, false, A, A>(k, f, p, x, ys, acc),
                29 => body::<T, A, true, A, B>(k, f, p, x, ys, acc),
                30 => body::<T, A, true, A, A>(k, f, p, x, ys, acc),
                31 => body::<T, A, true, A, T>(k, f, p, x, ys, acc),
                32 => body::<T, A, true, T, B>(k, f, p, x, ys, acc),
                33 => body::<T, A, true, T, A>(k, f, p, x, ys, acc),
                34 => body::<T, A, true, T, T>(k, f, p, x, ys, acc),
                35 => body::<T, T, false, A, A>(k, f, p, x, ys, acc),
                36 => body::<T, T, true, A, B>(k, f, p, x, ys, acc),
                37 => body::<T, T, true, A, A>(k, f, p, x, ys, acc),
                38 => body::<T, T, true, A, T>(k, f, p, x, ys, acc),
                39 => body::<T, T, true, T, B>(k, f, p, x, ys, acc),
                40 => body::<T, T, true, T, A>(k, f, p, x, ys, acc),
                41 => body::<T, T, true, T, T>(k, f, p, x, ys, acc),
                _ => {
                    let (kap, cnt) = fallback(f, p, x, ys);
                    for h in 0..2 {
                        acc.0[h] = _mm256_add_ps(acc.0[h], kap[h]);
                        acc.1[h] = _mm256_add_epi32(acc.1[h], cnt[h]);
                    }
                }
            }
        }
    }

    /// One block of [`row`] with its sides fixed: goal cones `GC`, goal rods `GR`, and with
    /// `NOW` the current rendering's `NC`, `NR` (no `s+` anywhere, `Mode::Full`). The
    /// operations of [`block`] in the same order.
    #[inline(always)]
    unsafe fn body<const GC: u8, const GR: u8, const NOW: bool, const NC: u8, const NR: u8>(
        k: &K,
        f: &Frame,
        p: &RowPtr,
        x: usize,
        ys: [F; 2],
        acc: &mut Acc,
    ) {
        // The two vectors written out (LLVM kept a loop over them, with its counter and the
        // results through memory: 1.2 instructions per pixel).
        unsafe {
            let (k0, c0) = half::<GC, GR, NOW, NC, NR>(k, f, p, x, ys[0]);
            acc.0[0] = _mm256_add_ps(acc.0[0], k0);
            acc.1[0] = _mm256_add_epi32(acc.1[0], c0);
            let (k1, c1) = half::<GC, GR, NOW, NC, NR>(k, f, p, x + 8, ys[1]);
            acc.0[1] = _mm256_add_ps(acc.0[1], k1);
            acc.1[1] = _mm256_add_epi32(acc.1[1], c1);
        }
    }

    /// One vector (8 pixels at `off`, Y `y`) of [`body`]: kappa, and -1 per counted lane.
    #[inline(always)]
    unsafe fn half<const GC: u8, const GR: u8, const NOW: bool, const NC: u8, const NR: u8>(
        k: &K,
        f: &Frame,
        p: &RowPtr,
        off: usize,
        y: F,
    ) -> (F, __m256i) {
        let (gc, gr, nc, nr) = (side_of(GC), side_of(GR), side_of(NC), side_of(NR));
        // SAFETY: as in `row`.
        unsafe {
            let zero = _mm256_setzero_ps();
            {
                let (l, m, s, r, y) = (
                    _mm256_loadu_ps(p.l.add(off)),
                    _mm256_loadu_ps(p.m.add(off)),
                    _mm256_loadu_ps(p.s.add(off)),
                    _mm256_loadu_ps(p.r.add(off)),
                    y,
                );
                // `block`'s prologue, written out again: as one shared `#[inline(always)]`
                // helper it cost 1.0 instruction per pixel more in `mesopic bench` (callgrind).
                let c = [
                    _mm256_max_ps(l, zero),
                    _mm256_max_ps(m, zero),
                    _mm256_max_ps(s, zero),
                ];
                let rr = _mm256_max_ps(r, zero);
                let den = _mm256_min_ps(_mm256_fmadd_ps(rr, sp(f.inv_h), k.one), k.max);
                let reff = _mm256_mul_ps(rr, rcp(k, den));
                let ycc = dot3(&f.cones.y, l, m, s);
                let smc = minus_t(k, &p.tapers[0], gc, y);
                let smr = minus_t(k, &p.tapers[1], gr, r);
                // The gain control once, where some rendering's rods see something.
                let (pg, rp, rl) = if GR != B || (NOW && NR != B) {
                    let pg = gain(k, f, &c, reff);
                    let rp = times_reff(&pg, reff);
                    let rl = dot3(&f.klh, rp[0], rp[1], rp[2]);
                    (pg, rp, rl)
                } else {
                    ([zero; 3], [zero; 3], zero)
                };
                // (Saturated lanes are set by `row` afterwards: see `masked`.)
                let lum = times_add(rl, smr, gr, times(ycc, smc, gc));
                _mm256_storeu_ps(p.lum.add(off), lum);
                let valid = _mm256_and_ps(
                    _mm256_cmp_ps::<_CMP_GE_OQ>(lum, k.min_pos),
                    _mm256_cmp_ps::<_CMP_LT_OQ>(lum, k.inf),
                );
                let lg = _mm256_mul_ps(log2(k, _mm256_max_ps(lum, k.min_pos)), k.log10_2);
                let log = _mm256_blendv_ps(k.neg_inf, lg, valid);
                _mm256_storeu_ps(p.log.add(off), log);
                let (cm, km) = (&f.cones.m, &f.kh);
                let srp = rods_in(&pg, reff, &rp, smr, gr);
                for ch in 0..3 {
                    let mut o = times(dot3(&cm[ch], l, m, s), smc, gc);
                    if GR != B {
                        o = rods_add(&km[ch], &srp, o);
                    }
                    _mm256_storeu_ps(p.rgb[ch].add(off), o);
                }
                let visible = _mm256_cmp_ps::<_CMP_GT_OQ>(lum, zero);
                // log > -inf exactly where valid (lg is finite there).
                let counted = valid;
                let (post, kappa) = match NOW {
                    true => {
                        let smc_t = minus_t(k, &p.tapers[2], nc, y);
                        let smr_t = minus_t(k, &p.tapers[3], nr, r);
                        let lum_t = times_add(rl, smr_t, nr, times(ycc, smc_t, nc));
                        let num = _mm256_max_ps(lum_t, zero);
                        let inv = rcp(k, _mm256_max_ps(lum, k.min_pos));
                        let post = _mm256_and_ps(visible, _mm256_mul_ps(num, inv));
                        (post, _mm256_and_ps(counted, post))
                    }
                    false => (_mm256_and_ps(visible, k.one), _mm256_and_ps(counted, k.one)),
                };
                _mm256_storeu_ps(p.post.add(off), post);
                (kappa, _mm256_castps_si256(counted))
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

/// Runs the block kernel on every block of the row from pixel `x0` (a padded block for the
/// tail) and hands each result to `sink`: the body of the row drivers below.
#[inline(always)]
fn for_blocks<O: Ops, const FULL: bool, S: Store>(
    fr: &Frame,
    inp: RowIn<'_>,
    x0: usize,
    sink: &mut S,
) {
    let w = inp.mask.len();
    let mut o = BlockOut::new();
    let mut x = x0;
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
        // (Only the x86_64 AVX2 row writes them before the blocks.)
        #[cfg_attr(not(target_arch = "x86_64"), allow(unused_mut))]
        let mut visible = [0u32; N];
        #[cfg_attr(not(target_arch = "x86_64"), allow(unused_mut))]
        let mut kappa = [0.0f32; N];
        #[cfg_attr(not(target_arch = "x86_64"), allow(unused_mut))]
        let mut x = 0;
        #[cfg(target_arch = "x86_64")]
        if O::AVX2 && fr.sqrt {
            // SAFETY: `O::AVX2` holds only in the AVX2 + FMA copies, run after the CPU check.
            x = unsafe { avx2::row(fr, &inp, out, &mut visible, &mut kappa) };
        }
        let mut sink = FullStore { out, visible, kappa };
        for_blocks::<O, true, _>(fr, inp, x, &mut sink);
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

#[cfg(test)]
multiversion_ops! {
    /// [`full_row_simd`] by the block kernel alone ([`block`] on every block, no specialised
    /// AVX2 row): what `render/tests.rs` checks the AVX2 row against bit for bit.
    pub(crate) fn full_row_blocks<O>(fr: &Frame, inp: RowIn<'_>, out: &mut RowOut<'_>) -> RowAcc {
        let mut sink = FullStore { out, visible: [0; N], kappa: [0.0; N] };
        for_blocks::<O, true, _>(fr, inp, 0, &mut sink);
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
        for_blocks::<O, false, _>(fr, inp, 0, &mut LogStore(log));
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
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 if isa.is_supported() => {
            // SAFETY: the CPU has AVX-512 F, BW, DQ and VL, AVX2 and FMA (checked).
            match unsafe { avx512::full_row(fr, &inp, out) } {
                Some(acc) => acc,
                // Rows the 512-bit row does not take: the AVX2 kernel, whole.
                None => full_row_simd(Isa::Avx2, fr, inp, out),
            }
        }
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

/// The encoder's vector table in AVX2 registers: 8 codes from 8 linear values with one gather
/// and one add ([`super::encode::Encoder::vector_parts`]: the code lands in each lane's top
/// byte), and 8 pixels' three codes stored as 24 interleaved bytes. Shared by
/// [`encode_rows_avx2`] and [`finish_rgb8_avx2`].
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
struct Avx2Codes {
    sh: std::arch::x86_64::__m128i,
    /// The least value the table indexes (every value below it codes 0, as it does).
    lo: std::arch::x86_64::__m256,
    /// The table's address minus its first cell's offset: indexed by the cell itself (only
    /// cells in the table are read).
    table: *const i32,
    /// Per channel, the top byte of each of the four pixels of a 128-bit lane to the
    /// channel's bytes among the lane's first 12 (R, G, B interleaved).
    pick: [std::arch::x86_64::__m256i; 3],
    /// The two lanes' 12 bytes to the first 24.
    join: std::arch::x86_64::__m256i,
}

/// [`Avx2Codes::pick`]'s bytes: byte 3 (the code) of pixel `q` of a 128-bit lane to byte
/// `3 q + ch`, -1 (zero) elsewhere.
#[cfg(target_arch = "x86_64")]
const PICK: [[i8; 32]; 3] = {
    let mut t = [[-1i8; 32]; 3];
    let mut ch = 0;
    while ch < 3 {
        let mut i = 0;
        while i < 32 {
            let j = i % 16;
            if j < 12 && j % 3 == ch {
                t[ch][i] = (4 * (j / 3) + 3) as i8;
            }
            i += 1;
        }
        ch += 1;
    }
    t
};

#[cfg(target_arch = "x86_64")]
impl Avx2Codes {
    /// # Safety
    /// The CPU must have AVX2; `enc` outlives every use (the table is read through a pointer).
    #[inline(always)]
    unsafe fn new(enc: &super::encode::Encoder) -> Avx2Codes {
        use std::arch::x86_64::*;
        let (table, shift, cell, lo) = enc.vector_parts();
        unsafe {
            Avx2Codes {
                sh: _mm_cvtsi32_si128(shift as i32),
                lo: _mm256_set1_ps(lo),
                table: (table.as_ptr() as *const i32).wrapping_sub(cell as usize),
                pick: PICK.map(|b| _mm256_loadu_si256(b.as_ptr() as *const __m256i)),
                join: _mm256_setr_epi32(0, 1, 2, 4, 5, 6, 3, 7),
            }
        }
    }

    /// The codes of 8 values at most 1 or NaN (clamped here to at least the table's least
    /// value, NaN to it), each in its lane's top byte (the rest is not zero).
    ///
    /// # Safety
    /// The CPU must have AVX2; no lane of `v` above 1 (the index would pass the table's end).
    #[inline(always)]
    unsafe fn code(&self, v: std::arch::x86_64::__m256) -> std::arch::x86_64::__m256i {
        use std::arch::x86_64::*;
        unsafe {
            // max returns its second operand on NaN: NaN to `lo`.
            let bits = _mm256_castps_si256(_mm256_max_ps(v, self.lo));
            let e = _mm256_i32gather_epi32::<4>(self.table, _mm256_srl_epi32(bits, self.sh));
            _mm256_add_epi32(e, bits)
        }
    }

    /// Stores 8 pixels' codes ([`Avx2Codes::code`]) as 24 interleaved bytes R, G, B at `dst`;
    /// with `wide`, by one 32-byte store whose last 8 bytes are zeros.
    ///
    /// # Safety
    /// The CPU must have AVX2; `dst` is valid for 24 bytes of writes, 32 with `wide`.
    #[inline(always)]
    unsafe fn store(
        &self,
        r: std::arch::x86_64::__m256i,
        g: std::arch::x86_64::__m256i,
        b: std::arch::x86_64::__m256i,
        dst: *mut u8,
        wide: bool,
    ) {
        use std::arch::x86_64::*;
        unsafe {
            let px = _mm256_or_si256(
                _mm256_shuffle_epi8(r, self.pick[0]),
                _mm256_or_si256(
                    _mm256_shuffle_epi8(g, self.pick[1]),
                    _mm256_shuffle_epi8(b, self.pick[2]),
                ),
            );
            let packed = _mm256_permutevar8x32_epi32(px, self.join);
            if wide {
                _mm256_storeu_si256(dst as *mut __m256i, packed);
                return;
            }
            _mm_storeu_si128(dst as *mut __m128i, _mm256_castsi256_si128(packed));
            _mm_storel_epi64(
                dst.add(16) as *mut __m128i,
                _mm256_extracti128_si256::<1>(packed),
            );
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
    let (l0, rest) = lin.split_at(w);
    let (l1, l2) = rest.split_at(w);
    let mut x = 0;
    // SAFETY (whole block): loads read x..x + 8 <= w of rows w long; the 24-byte store writes
    // 3x..3x + 24 <= 3w.
    unsafe {
        let codes = Avx2Codes::new(enc);
        let one = _mm256_set1_ps(1.0);
        // At most 1 (min returns its second operand on NaN: NaN stays, `code` takes it).
        let code = |v: __m256| codes.code(_mm256_min_ps(one, v));
        let o = out.as_mut_ptr();
        while x + 8 <= w {
            let r = code(_mm256_loadu_ps(l0.as_ptr().add(x)));
            let g = code(_mm256_loadu_ps(l1.as_ptr().add(x)));
            let b = code(_mm256_loadu_ps(l2.as_ptr().add(x)));
            codes.store(r, g, b, o.add(3 * x), false);
            x += 8;
        }
    }
    for (i, px) in out[3 * x..3 * w].chunks_exact_mut(3).enumerate() {
        px[0] = enc.encode(l0[x + i]);
        px[1] = enc.encode(l1[x + i]);
        px[2] = enc.encode(l2[x + i]);
    }
}

/// The runs of 8 pixels of [`finish_rgb8_avx2`] from `x` while `x + 8 <= end`, each stored
/// by [`Avx2Codes::store`] (`WIDE`: 32 bytes, one store); returns where they stopped and
/// `sat` minus the saturated lanes. (A const parameter, so that the two loops are compiled
/// apart: with a `bool` LLVM kept one loop and tested it per run.)
///
/// # Safety
/// As [`finish_rgb8_avx2`]'s loop: AVX2, every row at least `end` long, `out` (at `o`)
/// `3 end` bytes long, and `3 end + 8` with `WIDE`.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn finish_runs<const WIDE: bool>(
    k: &FinishK,
    inp: &FinishIn<'_>,
    codes: &Avx2Codes,
    o: *mut u8,
    mut x: usize,
    end: usize,
    mut sat: std::arch::x86_64::__m256i,
) -> (usize, std::arch::x86_64::__m256i) {
    use std::arch::x86_64::*;
    // SAFETY: the caller's contract.
    unsafe {
        let zero = _mm256_setzero_ps();
        let one = _mm256_set1_ps(1.0);
        let dim = _mm256_set1_ps(k.dim);
        let one_bits = _mm256_castps_si256(one);
        let zi = _mm256_setzero_si256();
        while x + 8 <= end {
            let f = _mm256_mul_ps(
                _mm256_mul_ps(
                    _mm256_loadu_ps(inp.gains.as_ptr().add(x)),
                    _mm256_loadu_ps(inp.post.as_ptr().add(x)),
                ),
                dim,
            );
            let mut c = [
                _mm256_mul_ps(_mm256_loadu_ps(inp.rgb[0].as_ptr().add(x)), f),
                _mm256_mul_ps(_mm256_loadu_ps(inp.rgb[1].as_ptr().add(x)), f),
                _mm256_mul_ps(_mm256_loadu_ps(inp.rgb[2].as_ptr().add(x)), f),
            ];
            // Inside the cube where the bits of every channel, as unsigned, are at most 1.0's:
            // +0 to 1 (negatives, -0 and NaN are above; -0, which is inside, then only takes
            // the exact per-lane path below).
            let top_bits = _mm256_max_epu32(
                _mm256_castps_si256(c[0]),
                _mm256_max_epu32(_mm256_castps_si256(c[1]), _mm256_castps_si256(c[2])),
            );
            let inside = _mm256_cmpeq_epi32(_mm256_min_epu32(top_bits, one_bits), top_bits);
            if _mm256_movemask_epi8(inside) != -1 {
                let mut a = [[0.0f32; 8]; 3];
                for ch in 0..3 {
                    _mm256_storeu_ps(a[ch].as_mut_ptr(), c[ch]);
                }
                for i in 0..8 {
                    let m = gamut_map([a[0][i], a[1][i], a[2][i]], k.yw, true);
                    for ch in 0..3 {
                        a[ch][i] = m[ch];
                    }
                }
                for ch in 0..3 {
                    // Clamp to [0, 1] with NaN to 0 (max/min return their second operand on
                    // NaN); in-cube lanes are there already, so only this path clamps.
                    let v = _mm256_loadu_ps(a[ch].as_ptr());
                    c[ch] = _mm256_min_ps(_mm256_max_ps(v, zero), one);
                }
            }
            let mb = _mm_loadl_epi64(inp.mask.as_ptr().add(x) as *const __m128i);
            // Most runs of 8 have no saturated pixel: one test of the mask bytes, instead of
            // the lane masks and three selects (1.1 instructions per pixel).
            if _mm_testz_si128(mb, mb) != 0 {
                codes.store(
                    codes.code(c[0]),
                    codes.code(c[1]),
                    codes.code(c[2]),
                    o.add(3 * x),
                    WIDE,
                );
                x += 8;
                continue;
            }
            let white = _mm256_xor_si256(
                _mm256_cmpeq_epi32(_mm256_cvtepu8_epi32(mb), zi),
                _mm256_set1_epi32(-1),
            );
            // -1 per saturated lane.
            sat = _mm256_add_epi32(sat, white);
            let white = _mm256_castsi256_ps(white);
            let code = |ch: usize| codes.code(_mm256_blendv_ps(c[ch], one, white));
            codes.store(code(0), code(1), code(2), o.add(3 * x), WIDE);
            x += 8;
        }
        (x, sat)
    }
}

/// The whole final step of one row with AVX2 (`finish_map_simd` and [`encode_rows_avx2`] in
/// one loop, 8 pixels at a time): the codes go from registers to the interleaved bytes, with
/// no planar linear row stored and read back. The same numbers: the same products in the
/// same order; [`gamut_map`] per lane where some lane of the 8 is outside the cube (it
/// leaves in-gamut pixels bit for bit unchanged); saturated pixels 1 (code 255). Returns the
/// row's saturated pixels.
///
/// # Safety
/// The CPU must have AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
pub(super) unsafe fn finish_rgb8_avx2(
    k: &FinishK,
    inp: FinishIn<'_>,
    enc: &super::encode::Encoder,
    out: &mut [u8],
) -> u64 {
    use std::arch::x86_64::*;
    let w = inp
        .mask
        .len()
        .min(inp.gains.len())
        .min(inp.post.len())
        .min(inp.rgb[0].len())
        .min(inp.rgb[1].len())
        .min(inp.rgb[2].len())
        .min(out.len() / 3);
    let mut saturated: u64;
    let x;
    // SAFETY (whole block): loads read x..x + 8 <= w of rows at least w long; the stores
    // write 3x..3x + 24 <= 3w, or 3x..3x + 32 <= 3w in the wide runs (x + 11 <= w); every
    // value given to `Avx2Codes::code` is at most 1 (in-cube lanes, the clamped
    // gamut-mapped ones, white).
    unsafe {
        let codes = Avx2Codes::new(enc);
        let o = out.as_mut_ptr();
        // First while 32 bytes fit at 3x (the 8 past a run's 24, zero, are written over by
        // the next run's), then the last runs by a 16- and an 8-byte store.
        let (x1, sat) = finish_runs::<true>(
            k,
            &inp,
            &codes,
            o,
            0,
            w.saturating_sub(3),
            _mm256_setzero_si256(),
        );
        let (x2, sat) = finish_runs::<false>(k, &inp, &codes, o, x1, w, sat);
        x = x2;
        let mut lanes = [0i32; 8];
        _mm256_storeu_si256(lanes.as_mut_ptr() as *mut __m256i, sat);
        saturated = lanes.iter().map(|&v| u64::from(v.unsigned_abs())).sum();
    }
    for (i, px) in out[3 * x..3 * w].chunks_exact_mut(3).enumerate() {
        let c = finish_pixel(k, &inp, x + i, true);
        let white = inp.mask[x + i] != 0;
        saturated += u64::from(white);
        for ch in 0..3 {
            px[ch] = enc.encode(if white { 1.0 } else { c[ch] });
        }
    }
    saturated
}

/// The encoder on one row with `isa` (any but scalar; see [`encode_rows_auto`]).
pub(crate) fn encode_rows(isa: Isa, enc: &super::encode::Encoder, lin: &[f32], out: &mut [u8]) {
    #[cfg(target_arch = "x86_64")]
    if isa.without_avx512() == Isa::Avx2 && isa.is_supported() {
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
    #[cfg(target_arch = "x86_64")]
    if isa == Isa::Avx512 && isa.is_supported() && std::arch::is_x86_feature_detected!("avx512vbmi")
    {
        let _ = lin;
        let out = &mut out[..3 * w];
        // SAFETY: the CPU has AVX-512 F/BW/DQ/VL/VBMI and AVX2 (checked).
        return unsafe { super::finish_avx512::finish_rgb8_avx512(k, inp, enc, out) };
    }
    let isa = isa.without_avx512();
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
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 if isa.is_supported() => {
            let _ = lin;
            // SAFETY: the CPU has AVX2 (checked).
            unsafe { finish_rgb8_avx2(k, inp, enc, &mut out[..3 * w]) }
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
