//! The display encoder: linear display RGB in [0, 1] to 8-bit codes through the display's
//! transfer function (sRGB, a power law, or linear), by table lookup.
//!
//! The table is indexed by the square root of the linear value: entry `i` of `2^LUT_BITS + 1`
//! holds the code of the linear value `(i / 2^LUT_BITS)^2`. `u = sqrt(v)` becomes the index as
//! an unsigned fixed-point number with `LUT_BITS` fractional bits (`fixed::types::U18F14`,
//! rounded to nearest): the index is the number's bits, so the mapping is exact, documented
//! and identical on every CPU. Values are clamped to [0, 1] first (NaN counts as 0).
//!
//! Why the square root: a power law `v^(1/gamma)` has an unbounded slope at 0, so a table
//! uniform in `v` loses the darkest codes; in `u` the slope of every transfer here is bounded
//! (sRGB: `d/du 12.92 u^2 <= 1.4` on its toe, then at most 1.1; gamma 2.2: `0.91 u^-0.09`,
//! at most 2.2 at the first step). Why 14 bits: half a table step then moves the encoded
//! value by at most 2.2 * 255 / 2^15 = 0.02 code, so a table code differs from the exact
//! rounding by at most one, and only where the exact value sits within 0.02 of a half code.
//! The table is 16 KiB, resident in L1/L2 next to the row being encoded.

use fixed::types::U18F14;

use super::display::Transfer;

/// Fractional bits of the table index (see the module docs for why 14).
pub const LUT_BITS: u32 = 14;
/// Number of table entries: every multiple of `2^-LUT_BITS` in [0, 1].
pub const LUT_LEN: usize = (1 << LUT_BITS) + 1;

/// Linear [0, 1] -> 8-bit code through a transfer function.
#[derive(Debug, Clone)]
pub struct Encoder {
    lut: Box<[u8; LUT_LEN]>,
    transfer: Transfer,
}

impl Encoder {
    /// Builds the table for `transfer` (made once; [`Encoder::encode`] allocates nothing).
    pub fn new(transfer: Transfer) -> Encoder {
        let n = (LUT_LEN - 1) as f64;
        let mut lut = Box::new([0u8; LUT_LEN]);
        for (i, v) in lut.iter_mut().enumerate() {
            let u = i as f64 / n;
            *v = (transfer.encode(u * u) * 255.0).round() as u8;
        }
        Encoder { lut, transfer }
    }

    /// The transfer function of the table.
    pub fn transfer(&self) -> Transfer {
        self.transfer
    }

    /// The table: entry `i` is the code of the linear value `(i / 2^LUT_BITS)^2`.
    pub fn table(&self) -> &[u8; LUT_LEN] {
        &self.lut
    }

    /// The table index of a linear value: `round(sqrt(clamp(v, 0, 1)) * 2^LUT_BITS)` as
    /// fixed point.
    #[inline(always)]
    pub fn index(v: f32) -> usize {
        // max/min (not clamp) so NaN becomes 0 instead of propagating.
        #[allow(clippy::manual_clamp)]
        let v = v.max(0.0).min(1.0);
        U18F14::from_num(v.sqrt()).to_bits() as usize
    }

    /// The 8-bit code of a linear value.
    #[inline(always)]
    pub fn encode(&self, v: f32) -> u8 {
        // `index` is at most 2^LUT_BITS = LUT_LEN - 1.
        self.lut[Self::index(v).min(LUT_LEN - 1)]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_codes_are_within_one_of_exact_rounding() {
        for t in [Transfer::Srgb, Transfer::Gamma(2.2), Transfer::Linear] {
            let enc = Encoder::new(t);
            let mut off = 0usize;
            let n = 200_000;
            for i in 0..=n {
                let v = i as f32 / n as f32;
                let exact = (t.encode(f64::from(v)) * 255.0).round() as i32;
                let got = i32::from(enc.encode(v));
                assert!((got - exact).abs() <= 1, "{t:?} {v}: {got} vs {exact}");
                off += usize::from(got != exact);
            }
            // Only values within 0.02 code of a rounding boundary may differ.
            assert!(off * 100 < n, "{t:?}: {off} of {n} differ");
        }
    }

    #[test]
    fn ends_clamps_and_nan() {
        let enc = Encoder::new(Transfer::Srgb);
        assert_eq!(enc.encode(0.0), 0);
        assert_eq!(enc.encode(1.0), 255);
        assert_eq!(enc.encode(-3.0), 0);
        assert_eq!(enc.encode(7.0), 255);
        assert_eq!(enc.encode(f32::NAN), 0);
        assert_eq!(enc.encode(f32::INFINITY), 255);
        // 18% grey is sRGB code 118 (0.4614 * 255 = 117.6).
        assert_eq!(enc.encode(0.18), 118);
        assert_eq!(Encoder::index(0.25), 1 << (LUT_BITS - 1));
    }
}
