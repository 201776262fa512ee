//! Deterministic random numbers for the virtual camera: SplitMix64 streams seeded from (seed,
//! frame, row), so a frame is the same whatever the thread count, and standard normal deviates
//! from a 4096-entry quantile table (one table lookup per pixel instead of a Box-Muller pair).
//!
//! The table holds the normal quantiles at (i + 0.5) / 4096, rescaled to unit variance: a
//! discrete normal whose tails stop at about 3.6 sigma. For sensor noise that is
//! indistinguishable from a true normal at the scale of one frame (a 1 Mpx frame has ~300
//! pixels beyond 3 sigma either way; only the few beyond 3.6 sigma are clipped to it).

/// Entries of the quantile table (12 bits of a random word pick one).
pub const TABLE_BITS: u32 = 12;
/// Table length.
const TABLE_LEN: usize = 1 << TABLE_BITS;

/// SplitMix64 (Steele, Lea & Flood 2014): a 64-bit state, one add and a mix per draw; passes
/// BigCrush, and any seed (even 0) is good.
#[derive(Debug, Clone, Copy)]
pub struct SplitMix64(u64);

/// The golden-ratio increment of SplitMix64.
const GOLDEN: u64 = 0x9E37_79B9_7F4A_7C15;

impl SplitMix64 {
    /// A stream from a seed.
    pub fn new(seed: u64) -> Self {
        SplitMix64(seed)
    }

    /// A stream for one (seed, frame, row): the three are mixed so that neighbouring frames
    /// and rows get unrelated streams.
    pub fn for_row(seed: u64, frame: u64, row: u64) -> Self {
        let mut s = SplitMix64(seed ^ 0x5851_F42D_4C95_7F2D);
        let a = s.next_u64() ^ frame.wrapping_mul(0xD1B5_4A32_D192_ED03);
        let mut s = SplitMix64(a);
        let b = s.next_u64() ^ row.wrapping_mul(0xABC9_8388_FB8F_AC03);
        SplitMix64(SplitMix64(b).next_u64())
    }

    /// The next 64 random bits.
    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(GOLDEN);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// A uniform draw in [0, 1).
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }
}

/// Inverse of the standard normal CDF (Acklam's rational approximation, relative error below
/// 1.2e-9 over (0, 1)).
pub fn normal_quantile(p: f64) -> f64 {
    const A: [f64; 6] = [
        -3.969_683_028_665_376e1,
        2.209_460_984_245_205e2,
        -2.759_285_104_469_687e2,
        1.383_577_518_672_69e2,
        -3.066_479_806_614_716e1,
        2.506_628_277_459_239,
    ];
    const B: [f64; 5] = [
        -5.447_609_879_822_406e1,
        1.615_858_368_580_409e2,
        -1.556_989_798_598_866e2,
        6.680_131_188_771_972e1,
        -1.328_068_155_288_572e1,
    ];
    const C: [f64; 6] = [
        -7.784_894_002_430_293e-3,
        -3.223_964_580_411_365e-1,
        -2.400_758_277_161_838,
        -2.549_732_539_343_734,
        4.374_664_141_464_968,
        2.938_163_982_698_783,
    ];
    const D: [f64; 4] = [
        7.784_695_709_041_462e-3,
        3.224_671_290_700_398e-1,
        2.445_134_137_142_996,
        3.754_408_661_907_416,
    ];
    // Break-points between the central and the tail approximations.
    const P_LOW: f64 = 0.02425;
    let tail = |q: f64| {
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    };
    if p < P_LOW {
        tail((-2.0 * p.ln()).sqrt())
    } else if p <= 1.0 - P_LOW {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    } else {
        -tail((-2.0 * (1.0 - p).ln()).sqrt())
    }
}

/// The quantile table, mean 0 and variance exactly 1.
#[derive(Debug, Clone)]
pub struct NormalTable(Box<[f32; TABLE_LEN]>);

impl Default for NormalTable {
    fn default() -> Self {
        Self::new()
    }
}

impl NormalTable {
    /// Builds the table (once per camera).
    pub fn new() -> Self {
        let mut t = Box::new([0f32; TABLE_LEN]);
        let q: Vec<f64> = (0..TABLE_LEN)
            .map(|i| normal_quantile((i as f64 + 0.5) / TABLE_LEN as f64))
            .collect();
        let var = q.iter().map(|v| v * v).sum::<f64>() / TABLE_LEN as f64;
        let k = 1.0 / var.sqrt();
        for (dst, v) in t.iter_mut().zip(&q) {
            *dst = (v * k) as f32;
        }
        NormalTable(t)
    }

    /// The deviate picked by the low [`TABLE_BITS`] bits of `bits`.
    #[inline]
    pub fn pick(&self, bits: u64) -> f32 {
        self.0[(bits as usize) & (TABLE_LEN - 1)]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_match_known_values() {
        // Standard normal table values.
        assert!((normal_quantile(0.5)).abs() < 1e-12);
        assert!((normal_quantile(0.975) - 1.959_963_985).abs() < 1e-8);
        assert!((normal_quantile(0.001) + 3.090_232_306).abs() < 1e-8);
        assert!((normal_quantile(0.8413447461) - 1.0).abs() < 1e-8);
    }

    #[test]
    fn table_draws_have_unit_variance_and_normal_tails() {
        let t = NormalTable::new();
        let mut r = SplitMix64::new(7);
        let n = 400_000;
        let (mut s1, mut s2, mut beyond2) = (0.0f64, 0.0f64, 0usize);
        for _ in 0..n {
            let z = f64::from(t.pick(r.next_u64()));
            s1 += z;
            s2 += z * z;
            beyond2 += usize::from(z.abs() > 2.0);
        }
        let mean = s1 / n as f64;
        let var = s2 / n as f64 - mean * mean;
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var - 1.0).abs() < 0.01, "var {var}");
        // P(|z| > 2) = 4.55% for a normal.
        let frac = beyond2 as f64 / n as f64;
        assert!((frac - 0.0455).abs() < 0.002, "{frac}");
    }

    #[test]
    fn row_streams_are_deterministic_and_distinct() {
        let mut x = SplitMix64::for_row(1, 2, 3);
        let mut y = SplitMix64::for_row(1, 2, 3);
        assert_eq!(x.next_u64(), y.next_u64());
        let first = |s, f, r| SplitMix64::for_row(s, f, r).next_u64();
        let v = [
            first(1, 2, 3),
            first(1, 2, 4),
            first(1, 3, 3),
            first(2, 2, 3),
        ];
        for i in 0..4 {
            for j in i + 1..4 {
                assert_ne!(v[i], v[j]);
            }
        }
        let u = SplitMix64::new(0).next_f64();
        assert!((0.0..1.0).contains(&u));
    }
}
