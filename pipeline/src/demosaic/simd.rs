//! Run-time dispatch of the row kernels that are written once as plain slice loops.
//!
//! [`multiversion!`] compiles one `#[inline(always)]` body several times, each inside a
//! function with a `#[target_feature]` (AVX2 and SSE4.1 on x86_64, NEON on aarch64), so LLVM
//! vectorises it for that instruction set, and picks one with a single `match` on [`Isa`].
//! [`Isa::Scalar`] never reaches these kernels: it runs the per-pixel reference instead.
//!
//! [`Isa`]: crate::isa::Isa
//! [`Isa::Scalar`]: crate::isa::Isa::Scalar

/// `multiversion!(pub fn name(args) { body })` defines `name(isa, args)`.
macro_rules! multiversion {
    ($(#[$m:meta])* $vis:vis fn $name:ident($($arg:ident : $ty:ty),* $(,)?) $body:block) => {
        $(#[$m])*
        #[allow(clippy::too_many_arguments)]
        $vis fn $name(isa: $crate::isa::Isa, $($arg: $ty),*) {
            #[inline(always)]
            #[allow(clippy::too_many_arguments)]
            fn generic($($arg: $ty),*) $body

            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2")]
            #[allow(clippy::too_many_arguments)]
            unsafe fn avx2($($arg: $ty),*) { generic($($arg),*) }

            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "sse4.1")]
            #[allow(clippy::too_many_arguments)]
            unsafe fn sse41($($arg: $ty),*) { generic($($arg),*) }

            #[cfg(target_arch = "aarch64")]
            #[target_feature(enable = "neon")]
            #[allow(clippy::too_many_arguments)]
            unsafe fn neon($($arg: $ty),*) { generic($($arg),*) }

            // No 512-bit copy: AVX-512 CPUs run the AVX2 one.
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

pub(crate) use multiversion;
