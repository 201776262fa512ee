//! Instruction-set selection for the SIMD kernels.
//!
//! The CPU is detected once into an [`Isa`]; each kernel dispatches with one `match` on it. The
//! scalar version of every kernel stays compiled: it is the fallback and the reference that the
//! tests compare every SIMD version with (the fast_image_resize pattern).

use std::fmt;

/// An instruction set a kernel can be run with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Isa {
    /// Plain Rust, one sample at a time: the reference.
    Scalar,
    /// x86_64 SSE4.1 (128-bit lanes).
    Sse41,
    /// x86_64 AVX2 with FMA (256-bit lanes; the kernels use both, and every CPU with AVX2
    /// since Haswell and Zen has FMA).
    Avx2,
    /// x86_64 AVX-512 (F, BW, DQ and VL) on top of AVX2 and FMA (512-bit lanes). The kernels
    /// that have a 512-bit copy run it; every other kernel runs its AVX2 copy
    /// ([`Isa::without_avx512`]).
    Avx512,
    /// aarch64 NEON (128-bit lanes; always present on aarch64).
    Neon,
}

impl Isa {
    /// The best instruction set this CPU supports.
    pub fn detect() -> Isa {
        #[cfg(target_arch = "x86_64")]
        {
            if Isa::Avx512.is_supported() {
                return Isa::Avx512;
            }
            if Isa::Avx2.is_supported() {
                return Isa::Avx2;
            }
            if std::arch::is_x86_feature_detected!("sse4.1") {
                return Isa::Sse41;
            }
        }
        #[cfg(target_arch = "aarch64")]
        {
            return Isa::Neon;
        }
        #[allow(unreachable_code)]
        Isa::Scalar
    }

    /// Whether this CPU can run kernels compiled for `self`.
    pub fn is_supported(self) -> bool {
        match self {
            Isa::Scalar => true,
            #[cfg(target_arch = "x86_64")]
            Isa::Sse41 => std::arch::is_x86_feature_detected!("sse4.1"),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => {
                Isa::Avx2.is_supported()
                    && std::arch::is_x86_feature_detected!("avx512f")
                    && std::arch::is_x86_feature_detected!("avx512bw")
                    && std::arch::is_x86_feature_detected!("avx512dq")
                    && std::arch::is_x86_feature_detected!("avx512vl")
            }
            #[cfg(target_arch = "aarch64")]
            Isa::Neon => true,
            #[allow(unreachable_patterns)]
            _ => false,
        }
    }

    /// Every instruction set this CPU supports, scalar first (for tests and benchmarks).
    pub fn all_supported() -> impl Iterator<Item = Isa> {
        [Isa::Scalar, Isa::Sse41, Isa::Avx2, Isa::Avx512, Isa::Neon]
            .into_iter()
            .filter(|i| i.is_supported())
    }

    /// The name used on the command line and in reports.
    pub fn name(self) -> &'static str {
        match self {
            Isa::Scalar => "scalar",
            Isa::Sse41 => "sse4.1",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
            Isa::Neon => "neon",
        }
    }

    /// The set a kernel without a 512-bit copy runs: [`Isa::Avx2`] for [`Isa::Avx512`], `self`
    /// otherwise. Kernels dispatch on this, so each needs no arm of its own for AVX-512.
    pub fn without_avx512(self) -> Isa {
        match self {
            Isa::Avx512 => Isa::Avx2,
            other => other,
        }
    }

    /// Parses a command-line name; `auto` means [`Isa::detect`]. Unsupported sets are an error.
    pub fn parse(name: &str) -> Result<Isa, String> {
        let isa = match name {
            "auto" => return Ok(Isa::detect()),
            "scalar" => Isa::Scalar,
            "sse4.1" | "sse41" => Isa::Sse41,
            "avx2" => Isa::Avx2,
            "avx512" => Isa::Avx512,
            "neon" => Isa::Neon,
            other => {
                return Err(format!(
                    "unknown instruction set {other:?}; expected auto, scalar, sse4.1, avx2, avx512 or neon"
                ))
            }
        };
        if isa.is_supported() {
            Ok(isa)
        } else {
            Err(format!(
                "instruction set {} is not supported by this CPU",
                isa.name()
            ))
        }
    }
}

impl fmt::Display for Isa {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn detected_isa_is_supported_and_scalar_always_is() {
        assert!(Isa::detect().is_supported());
        assert_eq!(Isa::all_supported().next(), Some(Isa::Scalar));
        assert!(Isa::all_supported().any(|i| i == Isa::detect()));
    }

    #[test]
    fn names_round_trip_and_unknown_names_are_rejected() {
        for isa in Isa::all_supported() {
            assert_eq!(Isa::parse(isa.name()), Ok(isa));
        }
        assert_eq!(Isa::Avx512.without_avx512(), Isa::Avx2);
        assert_eq!(Isa::Neon.without_avx512(), Isa::Neon);
        assert!(Isa::parse("mmx")
            .unwrap_err()
            .contains("unknown instruction set"));
    }
}
