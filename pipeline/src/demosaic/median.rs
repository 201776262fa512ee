//! The paper's denoiser (section 3.1, step 3): the exact 7x7 median (radius 3, rank 24 of 49) of
//! one `u16` plane, with clamped (edge-replicating) borders.
//!
//! [`median7_rows`] is the fast kernel, [`median7_reference`] the slow obvious one (gather, sort,
//! take index 24) that the tests compare it with bit for bit.
//!
//! # How the fast kernel works
//! For each output row:
//! 1. The seven source rows it needs are kept, padded by 3 replicated samples on each side, in a
//!    ring of seven scratch rows (each source row is copied once per call). Rows are stored
//!    *de-interleaved*: even and odd padded columns apart (why: see step 3).
//! 2. Every padded column's seven samples are sorted once (`sort7`, 16 comparators) and the
//!    sorted columns are kept: the seven windows that contain a column share its sort.
//! 3. Each pair of neighbouring sorted columns starting at an odd padded column is merged once
//!    (`merge7`). Two neighbouring windows (output `x` even and `x + 1`) share six columns, i.e.
//!    three of these merged pairs; `median_pair` selects from them only ranks 17..=24 of those
//!    42 samples (the only ones that can be the median once one 7-column is added), then adds the
//!    left and the right column with the `k`-th-of-two-sorted-lists formula. So one network
//!    evaluation gives two outputs, and vector lane `j` handles outputs `2(k + j)` and
//!    `2(k + j) + 1`: that is why the rows are de-interleaved, and the two results are
//!    interleaved again when stored.
//!
//! The networks are generated (`median/gen.rs`, a test that re-derives `median/network.rs`) and
//! validated exhaustively by the 0-1 principle in the tests below. They are written once,
//! generic over a tiny vector trait (`Lanes`: load, store, min, max) implemented for plain `u16`
//! (the scalar path), SSE4.1, AVX2 and NEON. Per output pixel this costs about 32 + 21 + 105
//! min/max operations (sort, merge, select), spread over 1, 8 or 16 lanes. Steps 2 and 3 run on
//! column tiles of 512 pixels whose scratch rows have a constant stride, so the working set stays
//! in L1 and every load is one base register plus a fixed displacement.

use std::ops::Range;

use crate::error::PipelineError;
use crate::isa::Isa;
use crate::planes::Plane;

#[cfg(test)]
mod gen;
mod network;

use network::{median_pair, merge7, sort7};

/// Why 3: the paper's median radius (section 3.1, step 3).
const RADIUS: usize = 3;
/// Why 7: the window side, `2 * RADIUS + 1`; also the number of ring slots (a window needs seven
/// consecutive source rows, so `row % 7` never collides).
const TAPS: usize = 2 * RADIUS + 1;
/// Why 24: the median of 49 samples is the 25th smallest, index 24.
const MEDIAN_RANK: usize = TAPS * TAPS / 2;
/// Why 16: the widest vector used (AVX2, 16 `u16` lanes); scratch rows are rounded up to it.
const MAX_LANES: usize = 16;
/// Why 256: output pairs (512 pixels) per column tile; the tile's 28 scratch rows (16 KiB) then
/// stay in L1 next to the ring of source rows.
const TILE_PAIRS: usize = 256;
/// Why: a tile row also holds the two vectors of read-ahead past the tile's last pair slot; and
/// being a constant, every load in the networks is a base register plus a fixed displacement.
const TILE_STRIDE: usize = TILE_PAIRS + 2 * MAX_LANES;
/// Why: marks a ring slot that holds no source row yet.
const EMPTY_SLOT: usize = usize::MAX;

/// Scratch owned by one worker (one per rayon band); made once, reused every frame.
#[derive(Debug, Clone)]
pub struct Median7Scratch {
    /// The widest plane these buffers fit.
    width: usize,
    /// Length of one scratch row (one phase of one padded row, or one rank of sorted columns).
    cap: usize,
    /// Ring of padded source rows: `[slot][phase][cap]`, phase 0 = even padded columns.
    rows: Vec<u16>,
    /// Which source row each ring slot holds.
    slot_row: [usize; TAPS],
    /// One column tile of the current output row, rows of `TILE_STRIDE`: the sorted columns
    /// `[phase][rank]` (14 rows), then the merged pairs of sorted columns at odd padded columns
    /// `2k + 1` and `2k + 2` `[rank]` (14 rows).
    tile: Vec<u16>,
}

impl Median7Scratch {
    /// Buffers for planes up to `width` samples wide.
    pub fn new(width: usize) -> Self {
        // Two vectors of slack: the merge reads up to two pair slots past the last output pair,
        // the column sort three, each stage rounded up to whole vectors (see `rows_kernel`).
        let cap = width.div_ceil(2).next_multiple_of(MAX_LANES) + 2 * MAX_LANES;
        Median7Scratch {
            width,
            cap,
            rows: vec![0; TAPS * 2 * cap],
            slot_row: [EMPTY_SLOT; TAPS],
            tile: vec![0; 4 * TAPS * TILE_STRIDE],
        }
    }

    /// The widest plane these buffers fit without growing.
    pub fn width(&self) -> usize {
        self.width
    }
}

/// Writes the exact 7x7 median of `src` for output rows `rows` into `out`
/// (`out.len() == rows.len() * src.width()`, row-major). Borders: coordinates are clamped
/// (replicate the edge samples); never reads outside `src`. Allocates nothing.
///
/// Defensive behaviour on bad arguments (use [`median7_rows_checked`] to get an error instead):
/// rows past the plane are skipped, only as many rows as fit in `out` are written, an `isa` this
/// CPU lacks runs the scalar path, and a scratch made for a narrower plane is grown (the only
/// case that allocates).
pub fn median7_rows(
    isa: Isa,
    src: &Plane<u16>,
    rows: Range<usize>,
    out: &mut [u16],
    scratch: &mut Median7Scratch,
) {
    let (w, h) = (src.width(), src.height());
    if w == 0 || h == 0 {
        return;
    }
    let start = rows.start.min(h);
    let count = rows
        .end
        .clamp(start, h)
        .saturating_sub(start)
        .min(out.len() / w);
    let (rows, out) = (start..start + count, &mut out[..count * w]);
    if scratch.width < w {
        *scratch = Median7Scratch::new(w);
    }
    let isa = if isa.is_supported() {
        isa.without_avx512()
    } else {
        Isa::Scalar
    };
    // SAFETY (all arms): `isa` is supported by this CPU (checked above), and the scratch fits `w`.
    match isa {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { x86::rows_avx2(src, rows, out, scratch) },
        #[cfg(target_arch = "x86_64")]
        Isa::Sse41 => unsafe { x86::rows_sse41(src, rows, out, scratch) },
        #[cfg(target_arch = "aarch64")]
        Isa::Neon => unsafe { arm::rows_neon(src, rows, out, scratch) },
        _ => unsafe { rows_kernel::<Scalar>(src, rows, out, scratch) },
    }
}

/// [`median7_rows`], but a row range outside the plane, an `out` of the wrong length, or an
/// `isa` this CPU lacks is an error instead of being worked around.
pub fn median7_rows_checked(
    isa: Isa,
    src: &Plane<u16>,
    rows: Range<usize>,
    out: &mut [u16],
    scratch: &mut Median7Scratch,
) -> Result<(), PipelineError> {
    if rows.start > rows.end || rows.end > src.height() {
        return Err(PipelineError::geometry(
            "median rows",
            format!(
                "{rows:?} is not a row range of a plane {} rows high",
                src.height()
            ),
        ));
    }
    if out.len() != rows.len() * src.width() {
        return Err(PipelineError::geometry(
            "median output",
            format!(
                "{} samples given, {} rows of {} need {}",
                out.len(),
                rows.len(),
                src.width(),
                rows.len() * src.width()
            ),
        ));
    }
    if !isa.is_supported() {
        return Err(PipelineError::value(
            "isa",
            format!(
                "instruction set {} is not supported by this CPU",
                isa.name()
            ),
        ));
    }
    median7_rows(isa, src, rows, out, scratch);
    Ok(())
}

/// The slow obvious reference: gather the 49 clamped samples, sort, take index 24.
/// `dst` is resized to the size of `src` if it differs.
pub fn median7_reference(src: &Plane<u16>, dst: &mut Plane<u16>) {
    let (w, h) = (src.width(), src.height());
    if dst.width() != w || dst.height() != h {
        *dst = Plane::new(w, h);
    }
    let mut window = [0u16; TAPS * TAPS];
    for y in 0..h {
        for x in 0..w {
            for (i, sample) in window.iter_mut().enumerate() {
                let sy = (y + i / TAPS).saturating_sub(RADIUS).min(h - 1);
                let sx = (x + i % TAPS).saturating_sub(RADIUS).min(w - 1);
                *sample = src.row(sy)[sx];
            }
            window.sort_unstable();
            dst.row_mut(y)[x] = window[MEDIAN_RANK];
        }
    }
}

/// The two operations the networks are made of (a comparator is one of each).
trait MinMax: Copy {
    fn min(self, other: Self) -> Self;
    fn max(self, other: Self) -> Self;
}

/// A vector of `LANES` unsigned 16-bit samples.
trait Lanes: MinMax {
    const LANES: usize;
    /// Loads `LANES` samples from `p` (unaligned).
    ///
    /// # Safety
    /// `p..p + LANES` is readable and the CPU supports the vector's instruction set.
    unsafe fn load(p: *const u16) -> Self;
    /// Stores `LANES` samples to `p` (unaligned).
    ///
    /// # Safety
    /// `p..p + LANES` is writable and the CPU supports the vector's instruction set.
    unsafe fn store(self, p: *mut u16);
    /// Stores `even[0], odd[0], even[1], odd[1], ...` (`2 * LANES` samples) to `p`.
    ///
    /// # Safety
    /// `p..p + 2 * LANES` is writable and the CPU supports the vector's instruction set.
    unsafe fn store_pairs(even: Self, odd: Self, p: *mut u16);
}

/// The scalar path: one plain `u16` per "vector".
#[derive(Clone, Copy)]
struct Scalar(u16);

impl MinMax for Scalar {
    #[inline(always)]
    fn min(self, other: Self) -> Self {
        Scalar(Ord::min(self.0, other.0))
    }
    #[inline(always)]
    fn max(self, other: Self) -> Self {
        Scalar(Ord::max(self.0, other.0))
    }
}

impl Lanes for Scalar {
    const LANES: usize = 1;
    #[inline(always)]
    unsafe fn load(p: *const u16) -> Self {
        Scalar(p.read())
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut u16) {
        p.write(self.0)
    }
    #[inline(always)]
    unsafe fn store_pairs(even: Self, odd: Self, p: *mut u16) {
        p.write(even.0);
        p.add(1).write(odd.0);
    }
}

/// Copies source row `row` into its padded, de-interleaved form: padded column `px` holds
/// `row[clamp(px - 3)]`; `even[k]` is padded column `2k`, `odd[k]` column `2k + 1`.
fn fill_row(row: &[u16], even: &mut [u16], odd: &mut [u16]) {
    let last = row.len() - 1;
    let n = even.len().min(odd.len());
    let at = |px: usize| row[px.saturating_sub(RADIUS).min(last)];
    // Pair slots whose two columns need no clamping: 2k - 3 >= 0 and 2k + 1 - 3 <= last.
    let lo = 2.min(n);
    let hi = (row.len().div_ceil(2) + 1).clamp(lo, n);
    for k in 0..lo {
        even[k] = at(2 * k);
        odd[k] = at(2 * k + 1);
    }
    for k in hi..n {
        even[k] = at(2 * k);
        odd[k] = at(2 * k + 1);
    }
    if hi > lo {
        let pairs = row[2 * lo - RADIUS..2 * hi - RADIUS].chunks_exact(2);
        for ((e, o), p) in even[lo..hi].iter_mut().zip(&mut odd[lo..hi]).zip(pairs) {
            *e = p[0];
            *o = p[1];
        }
    }
}

/// The kernel, written once for every vector type (see the module docs for the steps).
///
/// # Safety
/// The CPU supports `V`'s instruction set, `rows` lie inside `src`, `out.len() ==
/// rows.len() * src.width()`, the plane is not empty and `s.width >= src.width()`.
#[inline(always)]
unsafe fn rows_kernel<V: Lanes>(
    src: &Plane<u16>,
    rows: Range<usize>,
    out: &mut [u16],
    s: &mut Median7Scratch,
) {
    let (w, h) = (src.width(), src.height());
    let l = V::LANES;
    let cap = s.cap;
    // Output pair slots (outputs 2k and 2k + 1), rounded up to whole vectors.
    let pairs = w.div_ceil(2).next_multiple_of(l);
    debug_assert!(pairs + 2 * MAX_LANES <= cap && rows.end <= h && out.len() == rows.len() * w);

    // The ring may hold rows of another plane from the previous call.
    s.slot_row = [EMPTY_SLOT; TAPS];
    for (i, y) in rows.enumerate() {
        // Step 1: the seven source rows, padded and de-interleaved.
        let mut taps = [0usize; TAPS];
        for (d, tap) in taps.iter_mut().enumerate() {
            let sy = (y + d).saturating_sub(RADIUS).min(h - 1);
            let slot = sy % TAPS;
            if s.slot_row[slot] != sy {
                let phases = &mut s.rows[slot * 2 * cap..(slot + 1) * 2 * cap];
                let (even, odd) = phases.split_at_mut(cap);
                fill_row(src.row(sy), even, odd);
                s.slot_row[slot] = sy;
            }
            *tap = slot;
        }
        let ring = s.rows.as_ptr();
        let tile = s.tile.as_mut_ptr();
        let out_row = &mut out[i * w..(i + 1) * w];
        for k0 in (0..pairs).step_by(TILE_PAIRS) {
            // Each stage of the tile reads a little ahead of the next one: the selection reads
            // merged pairs up to slot 2 and sorted columns up to slot 3 past its last pair.
            let n = (pairs - k0).min(TILE_PAIRS);
            let merged_len = (n + 2).next_multiple_of(l);
            let sorted_len = (merged_len + 1).next_multiple_of(l);
            debug_assert!(sorted_len <= TILE_STRIDE);

            // Step 2: sort every padded column of the tile once.
            for phase in 0..2 {
                let inp: [*const u16; TAPS] =
                    std::array::from_fn(|d| ring.add((taps[d] * 2 + phase) * cap + k0));
                let dst = tile.add(phase * TAPS * TILE_STRIDE);
                for j in (0..sorted_len).step_by(l) {
                    let column = sort7(std::array::from_fn(|d| V::load(inp[d].add(j))));
                    for (r, value) in column.into_iter().enumerate() {
                        value.store(dst.add(r * TILE_STRIDE + j));
                    }
                }
            }

            // Step 3a: merge sorted columns 2k + 1 (odd phase, slot k) and 2k + 2 (even, k + 1).
            // Constant row strides let every load be one base register plus a displacement.
            let even = tile as *const u16;
            let odd = even.add(TAPS * TILE_STRIDE);
            let merged = tile.add(2 * TAPS * TILE_STRIDE);
            for j in (0..merged_len).step_by(l) {
                let a = std::array::from_fn(|r| V::load(odd.add(r * TILE_STRIDE + j)));
                let b = std::array::from_fn(|r| V::load(even.add(r * TILE_STRIDE + j + 1)));
                for (r, value) in merge7(&a, &b).into_iter().enumerate() {
                    value.store(merged.add(r * TILE_STRIDE + j));
                }
            }

            // Step 3b: outputs 2k and 2k + 1 (windows at padded columns 2k..=2k+6, 2k+1..=2k+7).
            let merged = merged as *const u16;
            for j in (0..n).step_by(l) {
                let c0 = std::array::from_fn(|r| V::load(even.add(r * TILE_STRIDE + j)));
                let m1 = std::array::from_fn(|r| V::load(merged.add(r * TILE_STRIDE + j)));
                let m3 = std::array::from_fn(|r| V::load(merged.add(r * TILE_STRIDE + j + 1)));
                let m5 = std::array::from_fn(|r| V::load(merged.add(r * TILE_STRIDE + j + 2)));
                let c7 = std::array::from_fn(|r| V::load(odd.add(r * TILE_STRIDE + j + 3)));
                let (left, right) = median_pair(&c0, &m1, &m3, &m5, &c7);
                let x = 2 * (k0 + j);
                if x + 2 * l <= w {
                    V::store_pairs(left, right, out_row.as_mut_ptr().add(x));
                } else {
                    // The last, partial vector: through a buffer, then only the samples that
                    // exist.
                    let mut buf = [0u16; 2 * MAX_LANES];
                    V::store_pairs(left, right, buf.as_mut_ptr());
                    out_row[x..].copy_from_slice(&buf[..w - x]);
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    //! SSE4.1 and AVX2 vectors of `u16` for the median kernel.

    use super::{rows_kernel, Lanes, Median7Scratch, MinMax};
    use crate::planes::Plane;
    use std::arch::x86_64::*;
    use std::ops::Range;

    /// Eight lanes. Values of this type are only made by `load`, inside `rows_sse41`, which
    /// runs only where SSE4.1 was detected: that makes the intrinsic calls below sound.
    #[derive(Clone, Copy)]
    pub(super) struct Sse41(__m128i);

    impl MinMax for Sse41 {
        #[inline(always)]
        fn min(self, other: Self) -> Self {
            // SAFETY: see the type's docs.
            Sse41(unsafe { _mm_min_epu16(self.0, other.0) })
        }
        #[inline(always)]
        fn max(self, other: Self) -> Self {
            // SAFETY: see the type's docs.
            Sse41(unsafe { _mm_max_epu16(self.0, other.0) })
        }
    }

    impl Lanes for Sse41 {
        const LANES: usize = 8;
        #[inline(always)]
        unsafe fn load(p: *const u16) -> Self {
            Sse41(_mm_loadu_si128(p.cast()))
        }
        #[inline(always)]
        unsafe fn store(self, p: *mut u16) {
            _mm_storeu_si128(p.cast(), self.0)
        }
        #[inline(always)]
        unsafe fn store_pairs(even: Self, odd: Self, p: *mut u16) {
            _mm_storeu_si128(p.cast(), _mm_unpacklo_epi16(even.0, odd.0));
            _mm_storeu_si128(p.add(8).cast(), _mm_unpackhi_epi16(even.0, odd.0));
        }
    }

    /// Sixteen lanes; made only inside `rows_avx2` (see [`Sse41`] for why that matters).
    #[derive(Clone, Copy)]
    pub(super) struct Avx2(__m256i);

    impl MinMax for Avx2 {
        #[inline(always)]
        fn min(self, other: Self) -> Self {
            // SAFETY: see the type's docs.
            Avx2(unsafe { _mm256_min_epu16(self.0, other.0) })
        }
        #[inline(always)]
        fn max(self, other: Self) -> Self {
            // SAFETY: see the type's docs.
            Avx2(unsafe { _mm256_max_epu16(self.0, other.0) })
        }
    }

    impl Lanes for Avx2 {
        const LANES: usize = 16;
        #[inline(always)]
        unsafe fn load(p: *const u16) -> Self {
            Avx2(_mm256_loadu_si256(p.cast()))
        }
        #[inline(always)]
        unsafe fn store(self, p: *mut u16) {
            _mm256_storeu_si256(p.cast(), self.0)
        }
        #[inline(always)]
        unsafe fn store_pairs(even: Self, odd: Self, p: *mut u16) {
            // unpack interleaves within each 128-bit half; the permutes put the halves in order.
            let lo = _mm256_unpacklo_epi16(even.0, odd.0);
            let hi = _mm256_unpackhi_epi16(even.0, odd.0);
            _mm256_storeu_si256(p.cast(), _mm256_permute2x128_si256::<0x20>(lo, hi));
            _mm256_storeu_si256(p.add(16).cast(), _mm256_permute2x128_si256::<0x31>(lo, hi));
        }
    }

    /// # Safety
    /// SSE4.1 is available, plus the conditions of [`rows_kernel`].
    #[target_feature(enable = "sse4.1")]
    pub(super) unsafe fn rows_sse41(
        src: &Plane<u16>,
        rows: Range<usize>,
        out: &mut [u16],
        s: &mut Median7Scratch,
    ) {
        rows_kernel::<Sse41>(src, rows, out, s)
    }

    /// # Safety
    /// AVX2 is available, plus the conditions of [`rows_kernel`].
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn rows_avx2(
        src: &Plane<u16>,
        rows: Range<usize>,
        out: &mut [u16],
        s: &mut Median7Scratch,
    ) {
        rows_kernel::<Avx2>(src, rows, out, s)
    }
}

#[cfg(target_arch = "aarch64")]
mod arm {
    //! NEON vectors of `u16` for the median kernel.

    use super::{rows_kernel, Lanes, Median7Scratch, MinMax};
    use crate::planes::Plane;
    use std::arch::aarch64::*;
    use std::ops::Range;

    /// Eight lanes. NEON is part of the aarch64 baseline, and values are only made inside
    /// `rows_neon`, so the intrinsic calls below are sound.
    #[derive(Clone, Copy)]
    pub(super) struct Neon(uint16x8_t);

    impl MinMax for Neon {
        #[inline(always)]
        fn min(self, other: Self) -> Self {
            // SAFETY: see the type's docs.
            Neon(unsafe { vminq_u16(self.0, other.0) })
        }
        #[inline(always)]
        fn max(self, other: Self) -> Self {
            // SAFETY: see the type's docs.
            Neon(unsafe { vmaxq_u16(self.0, other.0) })
        }
    }

    impl Lanes for Neon {
        const LANES: usize = 8;
        #[inline(always)]
        unsafe fn load(p: *const u16) -> Self {
            Neon(vld1q_u16(p))
        }
        #[inline(always)]
        unsafe fn store(self, p: *mut u16) {
            vst1q_u16(p, self.0)
        }
        #[inline(always)]
        unsafe fn store_pairs(even: Self, odd: Self, p: *mut u16) {
            vst2q_u16(p, uint16x8x2_t(even.0, odd.0))
        }
    }

    /// # Safety
    /// The conditions of [`rows_kernel`].
    #[target_feature(enable = "neon")]
    pub(super) unsafe fn rows_neon(
        src: &Plane<u16>,
        rows: Range<usize>,
        out: &mut [u16],
        s: &mut Median7Scratch,
    ) {
        rows_kernel::<Neon>(src, rows, out, s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 64 0-1 cases at once: bit `b` of every value belongs to case `b`; min = AND, max = OR.
    #[derive(Clone, Copy, PartialEq, Debug)]
    struct Bits(u64);

    impl MinMax for Bits {
        fn min(self, other: Self) -> Self {
            Bits(self.0 & other.0)
        }
        fn max(self, other: Self) -> Self {
            Bits(self.0 | other.0)
        }
    }

    /// A sorted 0-1 column with `ones` ones (at the top ranks), in every bit of `mask`.
    fn column(ones: usize, mask: u64) -> [Bits; 7] {
        std::array::from_fn(|r| Bits(if r >= 7 - ones { mask } else { 0 }))
    }

    /// A sorted 0-1 column whose count of ones, per bit `b`, is `count(b)`.
    fn column_by_bit(count: impl Fn(usize) -> usize) -> [Bits; 7] {
        let mut c = [Bits(0); 7];
        for b in 0..64 {
            for (r, v) in c.iter_mut().enumerate() {
                if r >= 7 - count(b) {
                    v.0 |= 1 << b;
                }
            }
        }
        c
    }

    #[test]
    fn sort7_sorts_every_0_1_input() {
        // 0-1 principle: a comparator network that sorts all 2^7 0-1 inputs sorts everything.
        for case in 0u32..128 {
            let v: [Bits; 7] = std::array::from_fn(|i| Bits(u64::from(case >> i & 1)));
            let ones = case.count_ones() as usize;
            assert_eq!(sort7(v), column(ones, 1), "input {case:07b}");
        }
    }

    #[test]
    fn merge7_merges_every_pair_of_sorted_0_1_columns() {
        for a in 0..=7 {
            for b in 0..=7 {
                let m = merge7(&column(a, 1), &column(b, 1));
                let expected: [Bits; 14] =
                    std::array::from_fn(|r| Bits(u64::from(r >= 14 - (a + b))));
                assert_eq!(m, expected, "{a} + {b} ones");
            }
        }
    }

    #[test]
    fn median_pair_selects_rank_24_for_every_0_1_input() {
        // After the column sort (exhaustively checked above) a 0-1 column is fixed by its count
        // of ones, so all 0-1 inputs of the two windows are the 8^8 choices of counts n0..n7.
        // Counts n6 and n7 go in the 64 bits; the median of a window is 1 iff it holds >= 25 ones.
        let c6 = column_by_bit(|b| b % 8);
        let c7 = column_by_bit(|b| b / 8);
        let mut checked = 0u64;
        for outer in 0..8usize.pow(6) {
            let n: [usize; 6] = std::array::from_fn(|i| outer / 8usize.pow(i as u32) % 8);
            let c: [[Bits; 7]; 6] = std::array::from_fn(|i| column(n[i], u64::MAX));
            let m1 = merge7(&c[1], &c[2]);
            let m3 = merge7(&c[3], &c[4]);
            let m5 = merge7(&c[5], &c6);
            let (left, right) = median_pair(&c[0], &m1, &m3, &m5, &c7);
            let (mut want_left, mut want_right) = (0u64, 0u64);
            for b in 0..64 {
                let shared: usize = n[1..].iter().sum::<usize>() + b % 8;
                want_left |= u64::from(shared + n[0] >= 25) << b;
                want_right |= u64::from(shared + b / 8 >= 25) << b;
            }
            assert_eq!((left.0, right.0), (want_left, want_right), "counts {n:?}");
            checked += 64;
        }
        assert_eq!(checked, 8u64.pow(8));
    }

    /// splitmix64: a tiny deterministic generator, so the tests need no dependency.
    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> u64 {
            self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^ (z >> 31)
        }
    }

    fn random_plane(rng: &mut Rng, w: usize, h: usize, range: u32) -> Plane<u16> {
        let data = (0..w * h)
            .map(|_| (rng.next() % u64::from(range)) as u16)
            .collect();
        Plane::from_vec(w, h, data).unwrap()
    }

    fn run(isa: Isa, src: &Plane<u16>, scratch: &mut Median7Scratch) -> Plane<u16> {
        let mut out = Plane::new(src.width(), src.height());
        median7_rows_checked(isa, src, 0..src.height(), out.data_mut(), scratch).unwrap();
        out
    }

    fn reference(src: &Plane<u16>) -> Plane<u16> {
        let mut out = Plane::new(0, 0);
        median7_reference(src, &mut out);
        out
    }

    #[test]
    fn every_isa_equals_the_reference_on_random_planes() {
        let sizes = [
            (1, 1),
            (2, 1),
            (1, 9),
            (3, 5),
            (7, 7),
            (8, 8),
            (17, 9),
            (16, 3),
            (31, 2),
            (32, 7),
            (33, 17),
            (47, 12),
            (64, 11),
            (100, 1),
            (1320, 40),
        ];
        let mut rng = Rng(7);
        // One scratch for all: it must not leak rows of one plane into the next.
        let mut scratch = Median7Scratch::new(1320);
        for (w, h) in sizes {
            // Full range, then a small one (many ties), then two values (all ties).
            for range in [65536, 5, 2] {
                let src = random_plane(&mut rng, w, h, range);
                let want = reference(&src);
                for isa in Isa::all_supported() {
                    let got = run(isa, &src, &mut scratch);
                    assert!(got == want, "{isa} differs on {w}x{h}, values < {range}");
                }
            }
        }
    }

    #[test]
    fn a_single_impulse_is_removed() {
        let mut src = Plane::new(20, 13);
        src.row_mut(6)[9] = 65535;
        let mut scratch = Median7Scratch::new(20);
        for isa in Isa::all_supported() {
            assert!(
                run(isa, &src, &mut scratch).data().iter().all(|&v| v == 0),
                "{isa}"
            );
        }
        let mut corner = Plane::new(5, 4);
        corner.row_mut(0)[0] = 65535;
        assert!(reference(&corner).data().iter().all(|&v| v == 0));
    }

    #[test]
    fn a_ramp_is_kept_in_the_interior() {
        // 3x + 50y over a 7x7 window is symmetric around the centre value, so the median is it.
        let (w, h) = (53, 30);
        let data = (0..w * h)
            .map(|i| (3 * (i % w) + 50 * (i / w)) as u16)
            .collect();
        let src = Plane::from_vec(w, h, data).unwrap();
        let mut scratch = Median7Scratch::new(w);
        for isa in Isa::all_supported() {
            let got = run(isa, &src, &mut scratch);
            for y in RADIUS..h - RADIUS {
                assert_eq!(
                    got.row(y)[RADIUS..w - RADIUS],
                    src.row(y)[RADIUS..w - RADIUS],
                    "{isa} row {y}"
                );
            }
        }
    }

    #[test]
    fn an_8x8_ramp_worked_by_hand() {
        // v = 10y + x. Since x <= 7 < 10, samples order by row first. A window's clamped rows
        // R and columns C: the median row value r* is R's middle (index 3) value; if `a` rows
        // are below r* and `g` rows equal it, the median is 10 r* + C[(24 - 7a) / g] (C sorted).
        // Rows 1..=6 have g = 1, a = 3, so C[3] = x: the ramp itself. Row 0 has R = 0,0,0,0,1,2,3
        // (g = 4, a = 0): C[6] = min(x + 3, 7). Row 7 has R = 4,5,6,7,7,7,7 (a = 3, g = 4):
        // C[0] = max(x - 3, 0) plus 70.
        let src = Plane::from_vec(
            8,
            8,
            (0..64).map(|i| (10 * (i / 8) + i % 8) as u16).collect(),
        )
        .unwrap();
        let mut want = src.clone();
        want.row_mut(0).copy_from_slice(&[3, 4, 5, 6, 7, 7, 7, 7]);
        want.row_mut(7)
            .copy_from_slice(&[70, 70, 70, 70, 71, 72, 73, 74]);
        assert_eq!(reference(&src), want);
        let mut scratch = Median7Scratch::new(8);
        for isa in Isa::all_supported() {
            assert_eq!(run(isa, &src, &mut scratch), want, "{isa}");
        }
    }

    #[test]
    fn row_ranges_equal_the_same_rows_of_a_full_run() {
        let mut rng = Rng(11);
        let (w, h) = (45, 29);
        let src = random_plane(&mut rng, w, h, 65536);
        let mut scratch = Median7Scratch::new(w);
        for isa in Isa::all_supported() {
            let full = run(isa, &src, &mut scratch);
            for rows in [0..1, 0..4, 3..10, 5..17, 25..29, 28..29, 10..10] {
                let mut out = vec![1u16; rows.len() * w];
                median7_rows_checked(isa, &src, rows.clone(), &mut out, &mut scratch).unwrap();
                assert_eq!(
                    out,
                    full.data()[rows.start * w..rows.end * w],
                    "{isa} rows {rows:?}"
                );
            }
        }
    }

    #[test]
    fn bad_arguments_are_errors_or_harmless() {
        let src = Plane::new(10, 6);
        let mut scratch = Median7Scratch::new(4);
        let mut out = vec![7u16; 20];
        let err = median7_rows_checked(Isa::Scalar, &src, 5..7, &mut out, &mut scratch);
        assert!(matches!(
            err,
            Err(PipelineError::Geometry {
                field: "median rows",
                ..
            })
        ));
        let err = median7_rows_checked(Isa::Scalar, &src, 0..3, &mut out, &mut scratch);
        assert!(matches!(
            err,
            Err(PipelineError::Geometry {
                field: "median output",
                ..
            })
        ));
        // The unchecked call skips what does not fit, grows the narrow scratch, never panics.
        median7_rows(Isa::Scalar, &src, 4..9, &mut out, &mut scratch);
        assert_eq!(out, [0u16; 20]);
        assert!(scratch.width() >= 10);
        median7_rows(Isa::Scalar, &Plane::new(0, 3), 0..3, &mut out, &mut scratch);
    }

    /// Nanoseconds this thread has run on a CPU (Linux; updated at scheduler ticks, so only
    /// long spans are precise), so that a busy machine does not inflate the timing; the wall
    /// clock where that is not available.
    fn cpu_ns(wall: std::time::Instant) -> f64 {
        std::fs::read_to_string("/proc/thread-self/schedstat")
            .ok()
            .and_then(|s| s.split_whitespace().next()?.parse::<f64>().ok())
            .unwrap_or_else(|| wall.elapsed().as_nanos() as f64)
    }

    #[test]
    #[ignore = "timing; run with --ignored --nocapture"]
    fn speed_on_a_1320x736_plane() {
        let (w, h) = (1320, 736);
        let src = random_plane(&mut Rng(3), w, h, 65536);
        let mut scratch = Median7Scratch::new(w);
        let mut out = vec![0u16; w * h];
        let wall = std::time::Instant::now();
        for isa in Isa::all_supported() {
            // About half a second of work per instruction set, timed as a whole.
            let reps = if isa == Isa::Scalar { 6 } else { 100 };
            median7_rows(isa, &src, 0..h, &mut out, &mut scratch);
            let t = cpu_ns(wall);
            for _ in 0..reps {
                median7_rows(isa, &src, 0..h, &mut out, &mut scratch);
            }
            let per_plane = (cpu_ns(wall) - t) / reps as f64;
            println!(
                "median7 {isa:>7}: {:.2} ms per plane, {:.2} ns per pixel (thread CPU time)",
                per_plane * 1e-6,
                per_plane / (w * h) as f64
            );
        }
    }
}
