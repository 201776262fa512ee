//! Run-time dispatch of the render passes' block kernels (the demosaic's `multiversion!`
//! pattern, kept here so that the render module does not reach into the demosaic's private
//! module).
//!
//! [`multiversion!`] compiles one `#[inline(always)]` body several times, each inside a
//! function with a `#[target_feature]` (AVX2 and SSE4.1 on x86_64, NEON on aarch64), so LLVM
//! vectorises the fixed-size lane loops for that instruction set, and picks one with a single
//! `match` on [`Isa`]. [`Isa::Scalar`] runs the body compiled for the baseline target; the
//! render passes send it to their per-pixel references instead.
//!
//! [`multiversion_ops!`] does the same for a body generic over an [`Ops`] type: the lane
//! operations LLVM cannot produce from plain Rust, the hardware reciprocal and reciprocal
//! square-root estimates (`rcpps`/`rsqrtps`, NEON `frecpe`/`frsqrte`) refined by Newton steps,
//! in place of a division (5 cycles a vector on the divider, the passes' bottleneck) or a
//! bit-trick square root. Each copy gets its own set's implementation; the baseline copy
//! ([`Plain`]) divides exactly.
//!
//! [`Isa`]: crate::isa::Isa
//! [`Isa::Scalar`]: crate::isa::Isa::Scalar

use super::fastmath;
use super::kernel::N;

/// Lane operations on one block of [`N`] values, in place (see the module docs). Accuracy:
/// relative error below 1e-6 for `rcp` on `|x|` in [1.2e-38, 8.5e37] (beyond, the estimate
/// is a flushed subnormal) and `rsqrt` on x in [1.2e-38, 3.4e38] (the vector kernels keep
/// their arguments there; `simd::tests` checks both; [`Plain`]'s `rsqrt`: 5e-6). `rsqrt` of
/// +inf is about 5e-20.
pub(crate) trait Ops {
    /// `x = 1 / x`.
    fn rcp(x: &mut [f32; N]);
    /// `x = 1 / sqrt(x)`.
    fn rsqrt(x: &mut [f32; N]);
    /// `a b + c`, fused (one rounding) where the instruction set has a fused multiply-add
    /// (AVX2 copies with FMA, NEON), else a multiply and an add.
    fn madd(a: f32, b: f32, c: f32) -> f32;
    /// Whether this is the AVX2 + FMA set (the render kernel then runs its hand-written
    /// AVX2 block; only x86_64 has one).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    const AVX2: bool = false;
}

/// The baseline: exact division, [`fastmath::rsqrt`].
pub(crate) struct Plain;

impl Ops for Plain {
    #[inline(always)]
    fn rcp(x: &mut [f32; N]) {
        for v in x.iter_mut() {
            *v = 1.0 / *v;
        }
    }
    #[inline(always)]
    fn rsqrt(x: &mut [f32; N]) {
        for v in x.iter_mut() {
            // +inf held at f32::MAX, as the hardware versions do.
            let c = if *v < f32::MAX { *v } else { f32::MAX };
            *v = fastmath::rsqrt(c);
        }
    }
    #[inline(always)]
    fn madd(a: f32, b: f32, c: f32) -> f32 {
        a * b + c
    }
}

/// AVX2 with FMA: `vrcpps` / `vrsqrtps` (relative error below 1.5 x 2^-12 = 3.7e-4) and one
/// Newton step each (error below 3 x (3.7e-4)^2 / 2 + rounding: 3e-7); fused multiply-adds.
#[cfg(target_arch = "x86_64")]
pub(crate) struct Avx2;

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::N;
    use std::arch::x86_64::*;

    /// # Safety
    /// The CPU must have AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    pub(super) unsafe fn rcp8(x: &mut [f32; N]) {
        for k in 0..N / 8 {
            // SAFETY: k * 8 + 8 <= N.
            unsafe {
                let p = x.as_mut_ptr().add(8 * k);
                let v = _mm256_loadu_ps(p);
                let r = _mm256_rcp_ps(v);
                // r + r (1 - v r)
                let e = _mm256_fnmadd_ps(v, r, _mm256_set1_ps(1.0));
                let r = _mm256_fmadd_ps(r, e, r);
                _mm256_storeu_ps(p, r);
            }
        }
    }

    /// # Safety
    /// The CPU must have AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    pub(super) unsafe fn rsqrt8(x: &mut [f32; N]) {
        for k in 0..N / 8 {
            // SAFETY: k * 8 + 8 <= N.
            unsafe {
                let p = x.as_mut_ptr().add(8 * k);
                // +inf to f32::MAX: its estimate times 0.5 v stays finite, the result ~5e-20.
                let v = _mm256_min_ps(_mm256_loadu_ps(p), _mm256_set1_ps(f32::MAX));
                let y = _mm256_rsqrt_ps(v);
                // y (1.5 - 0.5 v y^2)
                let h = _mm256_mul_ps(_mm256_set1_ps(0.5), v);
                let t = _mm256_fnmadd_ps(_mm256_mul_ps(h, y), y, _mm256_set1_ps(1.5));
                let y = _mm256_mul_ps(y, t);
                _mm256_storeu_ps(p, y);
            }
        }
    }

    /// # Safety
    /// The CPU must have SSE4.1.
    #[target_feature(enable = "sse4.1")]
    #[inline]
    pub(super) unsafe fn rcp4(x: &mut [f32; N]) {
        for k in 0..N / 4 {
            // SAFETY: k * 4 + 4 <= N.
            unsafe {
                let p = x.as_mut_ptr().add(4 * k);
                let v = _mm_loadu_ps(p);
                let r = _mm_rcp_ps(v);
                let r = _mm_mul_ps(r, _mm_sub_ps(_mm_set1_ps(2.0), _mm_mul_ps(v, r)));
                _mm_storeu_ps(p, r);
            }
        }
    }

    /// # Safety
    /// The CPU must have SSE4.1.
    #[target_feature(enable = "sse4.1")]
    #[inline]
    pub(super) unsafe fn rsqrt4(x: &mut [f32; N]) {
        for k in 0..N / 4 {
            // SAFETY: k * 4 + 4 <= N.
            unsafe {
                let p = x.as_mut_ptr().add(4 * k);
                let v = _mm_min_ps(_mm_loadu_ps(p), _mm_set1_ps(f32::MAX));
                let y = _mm_rsqrt_ps(v);
                let h = _mm_mul_ps(_mm_set1_ps(0.5), v);
                let t = _mm_mul_ps(_mm_mul_ps(h, y), y);
                let y = _mm_mul_ps(y, _mm_sub_ps(_mm_set1_ps(1.5), t));
                _mm_storeu_ps(p, y);
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
impl Ops for Avx2 {
    const AVX2: bool = true;
    #[inline(always)]
    fn rcp(x: &mut [f32; N]) {
        // SAFETY: only the AVX2 copies of `multiversion_ops!` bodies use `Avx2`, and they run
        // after the CPU check.
        unsafe { x86::rcp8(x) }
    }
    #[inline(always)]
    fn rsqrt(x: &mut [f32; N]) {
        // SAFETY: as in `rcp`.
        unsafe { x86::rsqrt8(x) }
    }
    #[inline(always)]
    fn madd(a: f32, b: f32, c: f32) -> f32 {
        // The AVX2 copies are compiled with FMA: one vfmadd per vector.
        a.mul_add(b, c)
    }
}

/// SSE4.1: `rcpps` / `rsqrtps` and one Newton step (as [`Avx2`]).
#[cfg(target_arch = "x86_64")]
pub(crate) struct Sse41;

#[cfg(target_arch = "x86_64")]
impl Ops for Sse41 {
    #[inline(always)]
    fn rcp(x: &mut [f32; N]) {
        // SAFETY: only the SSE4.1 copies use `Sse41`, after the CPU check.
        unsafe { x86::rcp4(x) }
    }
    #[inline(always)]
    fn rsqrt(x: &mut [f32; N]) {
        // SAFETY: as in `rcp`.
        unsafe { x86::rsqrt4(x) }
    }
    #[inline(always)]
    fn madd(a: f32, b: f32, c: f32) -> f32 {
        a * b + c
    }
}

/// NEON: `frecpe` / `frsqrte` (about 8 bits) and two Newton steps each through `frecps` /
/// `frsqrts` (about 16, then 23 bits).
#[cfg(target_arch = "aarch64")]
pub(crate) struct Neon;

#[cfg(target_arch = "aarch64")]
impl Ops for Neon {
    #[inline(always)]
    fn rcp(x: &mut [f32; N]) {
        use std::arch::aarch64::*;
        for k in 0..N / 4 {
            // SAFETY: k * 4 + 4 <= N; NEON is always present on aarch64.
            unsafe {
                let p = x.as_mut_ptr().add(4 * k);
                let v = vld1q_f32(p);
                let r = vrecpeq_f32(v);
                let r = vmulq_f32(r, vrecpsq_f32(v, r));
                let r = vmulq_f32(r, vrecpsq_f32(v, r));
                vst1q_f32(p, r);
            }
        }
    }
    #[inline(always)]
    fn rsqrt(x: &mut [f32; N]) {
        use std::arch::aarch64::*;
        for k in 0..N / 4 {
            // SAFETY: as in `rcp`.
            unsafe {
                let p = x.as_mut_ptr().add(4 * k);
                let v = vminq_f32(vld1q_f32(p), vdupq_n_f32(f32::MAX));
                let y = vrsqrteq_f32(v);
                let y = vmulq_f32(y, vrsqrtsq_f32(vmulq_f32(v, y), y));
                let y = vmulq_f32(y, vrsqrtsq_f32(vmulq_f32(v, y), y));
                vst1q_f32(p, y);
            }
        }
    }
    #[inline(always)]
    fn madd(a: f32, b: f32, c: f32) -> f32 {
        // fmla: NEON always has the fused multiply-add.
        a.mul_add(b, c)
    }
}

/// `multiversion!(fn name(args) -> Ret { body })` defines `name(isa, args) -> Ret`.
macro_rules! multiversion {
    ($(#[$m:meta])* $vis:vis fn $name:ident($($arg:ident : $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block) => {
        $(#[$m])*
        #[allow(clippy::too_many_arguments)]
        $vis fn $name(isa: $crate::isa::Isa, $($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            #[allow(clippy::too_many_arguments)]
            fn generic($($arg: $ty),*) $(-> $ret)? $body

            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2")]
            #[allow(clippy::too_many_arguments)]
            unsafe fn avx2($($arg: $ty),*) $(-> $ret)? { generic($($arg),*) }

            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "sse4.1")]
            #[allow(clippy::too_many_arguments)]
            unsafe fn sse41($($arg: $ty),*) $(-> $ret)? { generic($($arg),*) }

            #[cfg(target_arch = "aarch64")]
            #[target_feature(enable = "neon")]
            #[allow(clippy::too_many_arguments)]
            unsafe fn neon($($arg: $ty),*) $(-> $ret)? { generic($($arg),*) }

            // Kernels of these macros have no 512-bit copy: AVX-512 CPUs run the AVX2 one.
            let isa = isa.without_avx512();
            match isa {
                // SAFETY: each arm first checks (a cached atomic load) that the CPU has the
                // feature, and the bodies are safe Rust: the features change code generation.
                #[cfg(target_arch = "x86_64")]
                $crate::isa::Isa::Avx2 if isa.is_supported() => unsafe { avx2($($arg),*) },
                #[cfg(target_arch = "x86_64")]
                $crate::isa::Isa::Sse41 if isa.is_supported() => unsafe { sse41($($arg),*) },
                #[cfg(target_arch = "aarch64")]
                $crate::isa::Isa::Neon => unsafe { neon($($arg),*) },
                _ => generic($($arg),*),
            }
        }
    };
}

/// `multiversion_ops!(fn name<O>(args) -> Ret { body })`: as [`multiversion!`], with the body
/// generic over `O: Ops`, each copy instantiated with its instruction set's [`Ops`] (the AVX2
/// copy compiled with FMA as well).
macro_rules! multiversion_ops {
    ($(#[$m:meta])* $vis:vis fn $name:ident<$o:ident>($($arg:ident : $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block) => {
        $(#[$m])*
        #[allow(clippy::too_many_arguments)]
        $vis fn $name(isa: $crate::isa::Isa, $($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            #[allow(clippy::too_many_arguments)]
            fn generic<$o: $crate::render::simd::Ops>($($arg: $ty),*) $(-> $ret)? $body

            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2,fma")]
            #[allow(clippy::too_many_arguments)]
            unsafe fn avx2($($arg: $ty),*) $(-> $ret)? {
                generic::<$crate::render::simd::Avx2>($($arg),*)
            }

            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "sse4.1")]
            #[allow(clippy::too_many_arguments)]
            unsafe fn sse41($($arg: $ty),*) $(-> $ret)? {
                generic::<$crate::render::simd::Sse41>($($arg),*)
            }

            #[cfg(target_arch = "aarch64")]
            #[target_feature(enable = "neon")]
            #[allow(clippy::too_many_arguments)]
            unsafe fn neon($($arg: $ty),*) $(-> $ret)? {
                generic::<$crate::render::simd::Neon>($($arg),*)
            }

            // Kernels of these macros have no 512-bit copy: AVX-512 CPUs run the AVX2 one.
            let isa = isa.without_avx512();
            match isa {
                // SAFETY: as in `multiversion!`; the AVX2 copy also needs FMA (every AVX2 CPU
                // made has it; one without runs the SSE4.1 copy).
                #[cfg(target_arch = "x86_64")]
                $crate::isa::Isa::Avx2
                    if isa.is_supported() && std::arch::is_x86_feature_detected!("fma") =>
                {
                    unsafe { avx2($($arg),*) }
                }
                #[cfg(target_arch = "x86_64")]
                $crate::isa::Isa::Avx2 | $crate::isa::Isa::Sse41
                    if $crate::isa::Isa::Sse41.is_supported() =>
                {
                    unsafe { sse41($($arg),*) }
                }
                #[cfg(target_arch = "aarch64")]
                $crate::isa::Isa::Neon => unsafe { neon($($arg),*) },
                _ => generic::<$crate::render::simd::Plain>($($arg),*),
            }
        }
    };
}

pub(crate) use multiversion;
pub(crate) use multiversion_ops;

#[cfg(test)]
mod tests {
    use super::N;
    use crate::isa::Isa;

    multiversion_ops! {
        fn apply<O>(x: &[f32; N], r: &mut [f32; N], q: &mut [f32; N], m: &mut [f32; N]) {
            *r = *x;
            O::rcp(r);
            *q = *x;
            O::rsqrt(q);
            for i in 0..N {
                m[i] = O::madd(x[i], 0.75, -1.5);
            }
        }
    }

    #[test]
    fn ops_are_within_their_bound_on_every_isa() {
        let mut s = 5u64;
        let mut next = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 40) as f64 / (1u64 << 24) as f64
        };
        for isa in Isa::all_supported() {
            let mut worst = [0.0f64; 2];
            for _ in 0..4000 {
                // Log-uniform over the documented ranges.
                let x: [f32; N] = std::array::from_fn(|_| 10f64.powf(-37.9 + 75.8 * next()) as f32);
                let (mut r, mut q, mut m) = ([0.0; N], [0.0; N], [0.0; N]);
                apply(isa, &x, &mut r, &mut q, &mut m);
                for i in 0..N {
                    let v = f64::from(x[i]);
                    worst[0] = worst[0].max((f64::from(r[i]) * v - 1.0).abs());
                    worst[1] = worst[1].max((f64::from(q[i]) * v.sqrt() - 1.0).abs());
                    let want = v * 0.75 - 1.5;
                    // Fused or not: within an ulp or two of the larger term.
                    let scale = (v * 0.75).max(1.5);
                    assert!((f64::from(m[i]) - want).abs() <= 2.5e-7 * scale, "{isa}");
                }
                // Negative reciprocals too.
                let neg = x.map(|v| -v);
                apply(isa, &neg, &mut r, &mut q, &mut m);
                for i in 0..N {
                    worst[0] = worst[0].max((f64::from(r[i]) * f64::from(neg[i]) - 1.0).abs());
                }
            }
            println!(
                "{isa}: rcp {:.2e}, rsqrt {:.2e} worst relative error",
                worst[0], worst[1]
            );
            // The baseline's rsqrt is the bit trick of `fastmath::rsqrt` (5e-6).
            let rsqrt_bound = if isa == Isa::Scalar { 5e-6 } else { 1e-6 };
            assert!(
                worst[0] < 1e-6 && worst[1] < rsqrt_bound,
                "{isa}: {worst:?}"
            );
            // +inf: rsqrt finite and tiny (not NaN).
            let (mut r, mut q, mut m) = ([0.0; N], [0.0; N], [0.0; N]);
            apply(isa, &[f32::INFINITY; N], &mut r, &mut q, &mut m);
            assert!(q.iter().all(|&v| (0.0..1e-19).contains(&v)), "{isa}: {q:?}");
        }
    }
}
