//! The display encoder: linear display RGB in [0, 1] to 8-bit codes through the display's
//! transfer function (sRGB, a power law, or linear), by a table indexed by the bits of the
//! f32 value, with no square root, search or conversion on the way.
//!
//! For positive floats the order of the bit patterns is the order of the values, so the table
//! cuts `[0, 1]` into cells of `2^shift` consecutive bit patterns (a cell is a fixed share of
//! an octave: `2^(23 - shift)` cells per octave, 128 for sRGB). Each cell's entry holds the
//! code of the cell's first value and the low bits of the first value in the cell that
//! rounds to the next code (or `2^shift`: none). The code of `v` is then
//!
//! ```text
//! e    = table[(bits(v) >> shift) - first + 1]
//! code = (e >> 24) + (bits(v) & (2^shift - 1) >= (e & 0xff_ffff))
//! ```
//!
//! which is exactly `round(255 * transfer(v))` (computed in f64) for every f32 `v`: the table
//! is built with the shift at which no cell holds more than one code step (the encoder's
//! slope per octave is bounded: sRGB moves at most `255 * 1.055 / 2.4 * ln 2 = 78` codes per
//! octave, so 128 cells of an octave hold at most one step each), and each threshold is found
//! by bisection on the bit patterns. Values are clamped to [0, 1] first (NaN counts as 0).
//! Every value below the first cell encodes to 0 (entry 0, a cell with no step). sRGB needs
//! 13 octaves (codes are 0 below 1.5e-4): 1635 entries, 6.4 KiB, resident in L1 next to the row
//! being encoded; the vector encoder reads it with one AVX2 gather per 8 values.
//!
//! The AVX2 encoder reads a second table of the same cells ([`Encoder::vector_parts`]), whose
//! entry of cell `c` is `((code + 1) << 24) - thr - (c << shift)` (mod 2^32): added to the
//! value's bits, it gives `((code + 1) << 24) + low - thr`, whose top byte is the code above
//! (`code + 1` where `low >= thr`, else `code`), so a code costs the gather and one add (no
//! masks, compare or shifts), and sits in the byte that the interleaving shuffle picks. Its
//! index is the cell itself (`bits >> shift`, the table read from `cells_lo` on) after one
//! clamp of the value to at least the largest f32 below the first cell, which codes 0.

use super::display::Transfer;

/// Bit pattern of 1.0f32: the top of the table.
const ONE_BITS: u32 = 0x3f80_0000;
/// Coarsest cell (in bit patterns, as a shift): 2^16 patterns = 128 cells per octave, enough
/// for sRGB and gamma 2.2 (at most 0.9 code per cell); finer for steeper transfers.
const COARSEST_SHIFT: u32 = 16;
/// Finest cell tried (2^4 patterns: 2^19 cells per octave; only a gamma below about 0.005
/// would need more, and then the codes are within one of exact).
const FINEST_SHIFT: u32 = 4;
/// Entry value of "no step in this cell": above every low-bits value (`2^shift`) at any shift.
const NO_STEP: u32 = 0x00ff_ffff;

/// Linear [0, 1] -> 8-bit code through a transfer function.
#[derive(Debug, Clone)]
pub struct Encoder {
    /// The cells (see the module docs): entry 0 is the "below the table" cell (code 0, no
    /// step), entry `1 + i` the cell of bit patterns `(first + i) << shift ..`.
    table: Box<[u32]>,
    shift: u32,
    first: u32,
    /// The AVX2 encoder's table (module docs): the entries of cells `vec_cell..` with the
    /// cell's bits subtracted.
    vec_table: Box<[u32]>,
    /// The first cell of `vec_table`: the one below the table's (or 0 when the table starts
    /// at 0).
    vec_cell: u32,
    /// The least value the AVX2 encoder indexes: the largest f32 below cell `first` (its code
    /// is 0, as every value below it; 0 when `first` is 0, where the clamp to [0, 1] does).
    vec_lo: f32,
    transfer: Transfer,
}

/// The exact 8-bit code of a linear value (f64 transfer, round to nearest).
fn exact_code(t: Transfer, v: f32) -> u32 {
    let v = if v > 0.0 { v.min(1.0) } else { 0.0 };
    (t.encode(f64::from(v)) * 255.0).round() as u32
}

impl Encoder {
    /// Builds the table for `transfer` (made once; [`Encoder::encode`] allocates nothing).
    pub fn new(transfer: Transfer) -> Encoder {
        // The coarsest cells at which no cell holds two code steps.
        (FINEST_SHIFT + 1..=COARSEST_SHIFT)
            .rev()
            .find_map(|shift| Self::build(transfer, shift))
            // Only a gamma below about 0.005 gets here: its finest table takes the first step
            // of each cell (codes within one of exact).
            .unwrap_or_else(|| Self::build_lossy(transfer, FINEST_SHIFT))
    }

    /// The table at `shift`, or `None` when some cell holds more than one code step.
    fn build(transfer: Transfer, shift: u32) -> Option<Encoder> {
        let e = Self::build_lossy(transfer, shift);
        let code = |bits: u32| exact_code(transfer, f32::from_bits(bits));
        let last = ONE_BITS >> shift;
        for c in e.first..=last {
            let lo = c << shift;
            let hi = (lo | ((1 << shift) - 1)).min(ONE_BITS);
            if code(hi) > code(lo) + 1 {
                return None;
            }
        }
        Some(e)
    }

    /// The table at `shift`, each cell with its first code step only.
    fn build_lossy(transfer: Transfer, shift: u32) -> Encoder {
        let code = |bits: u32| exact_code(transfer, f32::from_bits(bits));
        let last = ONE_BITS >> shift;
        // The first cell: the highest cell start below which every value encodes to 0 (the
        // code is monotonic in the bit pattern: bisect over cells).
        let (mut lo, mut hi) = (0u32, last);
        if code(0) != 0 {
            hi = 0;
        }
        // Invariant: every value below cell `lo` codes 0; cell `hi + 1` does not qualify.
        while lo < hi {
            let mid = (lo + hi).div_ceil(2);
            if code((mid << shift) - 1) == 0 {
                lo = mid;
            } else {
                hi = mid - 1;
            }
        }
        let first = lo;
        let mut table = Vec::with_capacity((last - first + 2) as usize);
        table.push(NO_STEP);
        for c in first..=last {
            let start = c << shift;
            let end = (start | ((1 << shift) - 1)).min(ONE_BITS);
            let (c0, c1) = (code(start), code(end));
            let thr = if c1 == c0 {
                NO_STEP
            } else {
                // Smallest pattern in (start, end] whose code exceeds c0.
                let (mut a, mut b) = (start, end);
                while b - a > 1 {
                    let m = a + (b - a) / 2;
                    if code(m) > c0 {
                        b = m;
                    } else {
                        a = m;
                    }
                }
                b - start
            };
            table.push((c0 << 24) | thr);
        }
        // Entry `j` of `table` is cell `first + j - 1` (entry 0: every cell below, code 0 and
        // no step); `vec_table` starts at the cell below the table's, or at cell 0 (entry 1).
        let (vec_cell, skip, vec_lo) = if first > 0 {
            (first - 1, 0, f32::from_bits((first << shift) - 1))
        } else {
            (0, 1, 0.0)
        };
        let vec_table = table
            .iter()
            .skip(skip)
            .zip(vec_cell..)
            .map(|(&e, c)| {
                (((e >> 24) + 1) << 24)
                    .wrapping_sub(e & NO_STEP)
                    .wrapping_sub(c << shift)
            })
            .collect();
        Encoder {
            table: table.into_boxed_slice(),
            shift,
            first,
            vec_table,
            vec_cell,
            vec_lo,
            transfer,
        }
    }

    /// The transfer function of the table.
    pub fn transfer(&self) -> Transfer {
        self.transfer
    }

    /// The table's parts: the entries, the cell shift and the first cell (see the module
    /// docs; the tests read them).
    #[cfg(test)]
    pub(crate) fn parts(&self) -> (&[u32], u32, u32) {
        (&self.table, self.shift, self.first)
    }

    /// The AVX2 encoder's parts (module docs): its table, the cell shift, the table's first
    /// cell and the least value it indexes. For `v` in `[lo, 1]`, `table[(bits(v) >> shift) -
    /// first]` plus `bits(v)` has [`Encoder::encode`]'s code in its top byte.
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    pub(crate) fn vector_parts(&self) -> (&[u32], u32, u32, f32) {
        (&self.vec_table, self.shift, self.vec_cell, self.vec_lo)
    }

    /// The table entry index of a linear value (clamped to [0, 1], NaN as 0) and its low
    /// bits, the two numbers the vector encoders compute per lane.
    #[inline(always)]
    pub fn cell(&self, v: f32) -> (usize, u32) {
        let v = if v > 0.0 { v } else { 0.0 };
        let v = if v < 1.0 { v } else { 1.0 };
        let bits = v.to_bits();
        let c = ((bits >> self.shift) as i32 - self.first as i32 + 1).max(0) as usize;
        (c.min(self.table.len() - 1), bits & ((1 << self.shift) - 1))
    }

    /// The 8-bit code of a linear value.
    #[inline(always)]
    pub fn encode(&self, v: f32) -> u8 {
        let (c, low) = self.cell(v);
        let e = self.table[c];
        ((e >> 24) + u32::from(low >= (e & NO_STEP))) as u8
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The AVX2 encoder's arithmetic on one value (module docs): clamp to `[lo, 1]` (NaN to
    /// `lo`), one entry of the vector table plus the bits, the top byte.
    fn vector_code(enc: &Encoder, v: f32) -> u8 {
        let (table, shift, cell, lo) = enc.vector_parts();
        let v = if v < 1.0 { v } else { 1.0 };
        let v = if v > lo { v } else { lo };
        let bits = v.to_bits();
        (table[((bits >> shift) - cell) as usize].wrapping_add(bits) >> 24) as u8
    }

    #[test]
    fn table_codes_equal_exact_rounding() {
        for t in [
            Transfer::Srgb,
            Transfer::Gamma(2.2),
            Transfer::Gamma(1.0),
            Transfer::Gamma(0.5),
            Transfer::Gamma(6.0),
            Transfer::Linear,
        ] {
            let enc = Encoder::new(t);
            // Uniform samples, a log sweep down to the smallest normals, and both sides of
            // every threshold in the table (where a one-off would show first).
            let n = 200_000;
            let uniform = (0..=n).map(|i| i as f32 / n as f32);
            let logs = (0..30_000).map(|i| 10f32.powf(-38.0 + 38.0 * i as f32 / 30_000.0));
            for v in uniform.chain(logs) {
                assert_eq!(u32::from(enc.encode(v)), exact_code(t, v), "{t:?} {v}");
                assert_eq!(vector_code(&enc, v), enc.encode(v), "{t:?} {v}");
            }
            let (table, shift, first) = enc.parts();
            for (i, &e) in table.iter().enumerate().skip(1) {
                let thr = e & NO_STEP;
                if thr == NO_STEP {
                    continue;
                }
                let b = ((first + i as u32 - 1) << shift) + thr;
                for bits in [b - 1, b, b + 1] {
                    let v = f32::from_bits(bits);
                    assert_eq!(u32::from(enc.encode(v)), exact_code(t, v), "{t:?} {v}");
                    assert_eq!(vector_code(&enc, v), enc.encode(v), "{t:?} {v}");
                }
            }
            // Both ends of the vector table: the least value it indexes and those around it.
            let (_, _, _, lo) = enc.vector_parts();
            let lo_bits = lo.to_bits();
            for bits in [
                0,
                1,
                lo_bits.saturating_sub(1),
                lo_bits,
                lo_bits + 1,
                0x3f80_0000,
            ] {
                let v = f32::from_bits(bits);
                assert_eq!(vector_code(&enc, v), enc.encode(v), "{t:?} {v}");
            }
            println!("{t:?}: {} entries, shift {shift}", table.len());
        }
        // sRGB: 128 cells per octave from the cell holding 1.518e-4 (code 0.5) up to 1.0,
        // plus the cell below the table: 0x3f80 - 0x391f + 2 = 1635 entries.
        let srgb = Encoder::new(Transfer::Srgb);
        let (table, shift, _) = srgb.parts();
        assert_eq!((table.len(), shift), (1635, 16));
    }

    #[test]
    fn ends_clamps_and_nan() {
        let enc = Encoder::new(Transfer::Srgb);
        assert_eq!(enc.encode(0.0), 0);
        assert_eq!(enc.encode(-0.0), 0);
        assert_eq!(enc.encode(1e-30), 0);
        assert_eq!(enc.encode(1.0), 255);
        assert_eq!(enc.encode(-3.0), 0);
        assert_eq!(enc.encode(7.0), 255);
        assert_eq!(enc.encode(f32::NAN), 0);
        assert_eq!(enc.encode(f32::INFINITY), 255);
        assert_eq!(enc.encode(f32::NEG_INFINITY), 0);
        // 18% grey is sRGB code 118 (0.4614 * 255 = 117.6).
        assert_eq!(enc.encode(0.18), 118);
        // The toe: code 1 from 0.5 / (12.92 * 255) = 1.518e-4 on.
        assert_eq!(enc.encode(1.50e-4), 0);
        assert_eq!(enc.encode(1.53e-4), 1);
    }
}
