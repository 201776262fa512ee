//! The default denoiser: an impulse (hot/cold pixel) filter on the raw mosaic, as camera
//! pipelines run it. Each sample is clamped to the range of its nearest same-colour
//! neighbours ([`Layout::neighbours`]): an isolated outlier is pulled back into its
//! neighbourhood's range, while a fine line or an edge, which its neighbours share, passes
//! unchanged. The same pass subtracts the black level and caps samples at the white level.
//!
//! Kernels (all the reference's bits, [`impulse_pixel`]):
//! - AVX2 with a 4x4 tile (every PFNC sparse phase): the phase kernel. The rows within reach
//!   are kept de-interleaved by column phase (`x mod 4`) in a ring ([`ImpulseScratch`]); in
//!   that layout all outputs of one phase row share one neighbour set, and each neighbour is a
//!   contiguous row of samples, so each set is computed only on the quarter of the columns
//!   that uses it (the full-width kernel below computes every set on every column and blends;
//!   a row of the default tile has three sets). The border columns are the same blocks, with
//!   the lanes of neighbours outside the image masked.
//! - otherwise: each neighbour set over the full width, selected per column by a mask, and
//!   the `reach` border columns per pixel.

use super::layout::{Layout, MAX_NEIGHBOURS};
use super::simd::multiversion;
use crate::frame::MosaicView;
use crate::isa::Isa;

/// The reference: the filtered, black-subtracted sample at (x, y). Neighbours outside the
/// image are left out; a sample with none is kept as it is.
pub fn impulse_pixel(m: &MosaicView, layout: &Layout, filter: bool, x: usize, y: usize) -> u16 {
    let white = m.white_level();
    let v = m.row(y)[x].min(white);
    let v = if filter {
        let n = layout.n();
        let (mut lo, mut hi, mut any) = (u16::MAX, 0u16, false);
        for &(dx, dy) in &layout.neighbours[(y % n) * n + x % n] {
            let (sx, sy) = (x as isize + dx as isize, y as isize + dy as isize);
            if sx >= 0 && sy >= 0 && (sx as usize) < m.width() && (sy as usize) < m.height() {
                let s = m.row(sy as usize)[sx as usize].min(white);
                lo = lo.min(s);
                hi = hi.max(s);
                any = true;
            }
        }
        if any {
            v.clamp(lo, hi)
        } else {
            v
        }
    } else {
        v
    };
    v.saturating_sub(m.black_level())
}

/// The offsets of one neighbour set, and which columns (0xFFFF/0 over the full width) use it.
type NeighbourSet = (heapless::Vec<(i8, i8), MAX_NEIGHBOURS>, Vec<u16>);

/// The farthest a neighbour lies from its sample on either axis ([`Layout::neighbours`]: rings
/// up to 4 away and axial sites up to a tile, at most 4, away).
const MAX_REACH: usize = 4;

// The AVX2 clamp is compiled for every set size `1..=MAX_NEIGHBOURS` (the arms of `by_count!`
// in `impulse_rows` list them).
const _: () = assert!(MAX_NEIGHBOURS == 12);

/// A border column and the neighbours of its set that stay inside the image's columns, each as
/// (row `y + dy` as an index `dy + MAX_REACH` into the rows within reach, column `x + dx`).
type BorderColumn = (usize, heapless::Vec<(u8, usize), MAX_NEIGHBOURS>);

/// For each row phase, the distinct neighbour sets of its columns and which columns use each.
pub struct ImpulseRows {
    n: usize,
    width: usize,
    reach: usize,
    /// Per row phase: (offsets, column select mask 0xFFFF/0 over the full width).
    sets: Vec<Vec<NeighbourSet>>,
    /// Per row phase: the `reach` columns at each side, which the full-width vector kernel
    /// leaves out, with their neighbours' offsets already filtered by column (as the reference
    /// leaves out neighbours outside the image), so the per-pixel loop only tests rows.
    border: Vec<Vec<BorderColumn>>,
    /// The neighbours of every tile phase in the de-interleaved rows of [`ImpulseScratch`],
    /// where the AVX2 phase kernel runs (x86_64, 4x4 tiles, rows of at least
    /// [`MIN_PHASE_WIDTH`]).
    phase: Option<PhaseTable>,
}

/// A neighbour in the de-interleaved ring: (row `dy + MAX_REACH` of the rows within reach,
/// offset of the sample of output tile 0 in a ring slot, `q * stride + 1 + s`, and `s`), with
/// `q = (px + dx) mod 4` the neighbour's column phase, `s = floor((px + dx) / 4)` its shift in
/// tiles (-1, 0 or 1) and `stride = width / 4 + 2` (a phase row and a padding tile each side).
type PhaseNeighbour = (u8, usize, i8);

/// Per tile phase `py * 4 + px`: its neighbours in the ring.
type PhaseTable = Vec<heapless::Vec<PhaseNeighbour, MAX_NEIGHBOURS>>;

/// Tile side of the phase kernel: a 4x4 tile (every PFNC sparse phase) de-interleaves into
/// four phase rows, and neighbours at most 4 away ([`MAX_REACH`]) are then at most one tile
/// away in a phase row.
const PHASE_N: usize = 4;

/// Narrowest mosaic the phase kernel runs on: a phase row of more than L tiles, so its first
/// block (which holds the left border tile) and its last (the right one) never share a lane.
const MIN_PHASE_WIDTH: usize = PHASE_N * (L + 1);

/// Rows of the ring of de-interleaved mosaic rows: every row within reach of an output row.
const RING: usize = 2 * MAX_REACH + 1;

/// Per-worker scratch of the AVX2 phase kernel, made once per geometry: a ring of mosaic rows
/// de-interleaved by column phase (`[slot][phase][stride]`: sample `(4i + q, y)` at
/// `[y % RING][q][1 + i]`, with a padding tile each side that the kernel reads but masks), so
/// each neighbour set works only on the columns that use it; and the clamped outputs of one
/// row by phase (`[phase][m]`, `m = width / 4`) before they are interleaved again.
pub struct ImpulseScratch {
    /// The padding tiles stay 0 (never written), which `clamp_phase` relies on.
    // Empty and unread where the phase kernel does not exist (other than x86_64).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    ring: Vec<u16>,
    slot_row: [usize; RING],
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    out: Vec<u16>,
    /// Whether a call goes on from the rows the last one left in the ring (see
    /// [`ImpulseScratch::resuming`]); otherwise every call starts from an empty ring.
    keep: bool,
}

impl ImpulseScratch {
    /// Scratch for `table`'s geometry (empty where the phase kernel does not run).
    pub fn new(table: &ImpulseRows) -> Self {
        let w = if table.phase.is_some() {
            table.width
        } else {
            0
        };
        // Four phase rows of `w / 4 + 2` per slot.
        let slot = if w > 0 { w + 2 * PHASE_N } else { 0 };
        ImpulseScratch {
            ring: vec![0; RING * slot],
            slot_row: [usize::MAX; RING],
            out: vec![0; w],
            keep: false,
        }
    }

    /// Scratch whose calls go on from the rows the last call left in the ring: for row ranges
    /// of one mosaic in order (the serial bands), so the rows within reach above a range are
    /// not de-interleaved again. The caller must [`forget`](Self::forget) the ring for each
    /// new mosaic.
    pub fn resuming(table: &ImpulseRows) -> Self {
        ImpulseScratch {
            keep: true,
            ..ImpulseScratch::new(table)
        }
    }

    /// Empties the ring.
    pub fn forget(&mut self) {
        self.slot_row = [usize::MAX; RING];
    }
}

impl ImpulseRows {
    pub fn new(layout: &Layout, width: usize) -> Self {
        let n = layout.n();
        let mut reach = 0;
        let mut sets = Vec::with_capacity(n);
        for py in 0..n {
            let mut row_sets: Vec<NeighbourSet> = Vec::new();
            for px in 0..n {
                let offs = &layout.neighbours[py * n + px];
                for &(dx, dy) in offs {
                    reach = reach
                        .max(dx.unsigned_abs() as usize)
                        .max(dy.unsigned_abs() as usize);
                }
                let idx = match row_sets.iter().position(|(o, _)| o == offs) {
                    Some(i) => i,
                    None => {
                        row_sets.push((offs.clone(), vec![0; width]));
                        row_sets.len() - 1
                    }
                };
                for x in (px..width).step_by(n) {
                    row_sets[idx].1[x] = 0xFFFF;
                }
            }
            sets.push(row_sets);
        }
        let border = (0..n)
            .map(|py| {
                let cols =
                    (0..reach.min(width)).chain(width.saturating_sub(reach).max(reach)..width);
                cols.map(|x| {
                    let offs = &layout.neighbours[py * n + x % n];
                    let at = |&(dx, dy): &(i8, i8)| {
                        let sx = x as isize + dx as isize;
                        let ri = (dy as isize + MAX_REACH as isize) as u8;
                        (0..width as isize)
                            .contains(&sx)
                            .then_some((ri, sx as usize))
                    };
                    (x, offs.iter().filter_map(at).collect())
                })
                .collect()
            })
            .collect();
        assert!(reach <= MAX_REACH, "neighbours {reach} away");
        let phase_kernel = cfg!(target_arch = "x86_64") && n == PHASE_N && width >= MIN_PHASE_WIDTH;
        let stride = width / PHASE_N + 2;
        let phase = phase_kernel.then(|| {
            (0..n * n)
                .map(|ph| {
                    let px = ph % n;
                    let at = |&(dx, dy): &(i8, i8)| {
                        let c = px as isize + dx as isize;
                        let (q, s) = (c.rem_euclid(4) as usize, c.div_euclid(4));
                        // s >= -1 (|dx| <= 4), so the offset is not negative.
                        let off = (q * stride) as isize + 1 + s;
                        let row = (dy as isize + MAX_REACH as isize) as u8;
                        (row, off as usize, s as i8)
                    };
                    layout.neighbours[ph].iter().map(at).collect()
                })
                .collect()
        });
        ImpulseRows {
            n,
            width,
            reach,
            sets,
            border,
            phase,
        }
    }
}

/// Lanes per block (16 u16: one AVX2 register, two SSE/NEON registers).
const L: usize = 16;

/// Where `sel` is set: `out = min(clamp(v, lo, hi), white) - black` (saturating), with `lo`
/// and `hi` the minimum and maximum of the neighbour rows `nb`, all in one pass.
///
/// The same value as the reference, which caps every sample at white before the clamp: min
/// distributes over max, so `clamp(min(v, W), min(lo, W), min(hi, W)) = min(clamp(v, lo, hi), W)`
/// and one cap per output replaces one per neighbour.
///
/// `K` neighbour rows, each of the full length (a compile-time count keeps the row pointers in
/// registers and lets the optimiser drop every bounds check of the block loop).
#[inline(always)]
fn clamp_set_body<const K: usize>(
    out: &mut [u16],
    v: &[u16],
    nb: &[&[u16]],
    sel: &[u16],
    white: u16,
    black: u16,
) {
    let w = out.len();
    let nb: [&[u16]; K] = std::array::from_fn(|i| &nb[i][..w]);
    let (v, sel) = (&v[..w], &sel[..w]);
    let one = |lo: u16, hi: u16, v: u16, s: u16, o: u16| {
        let c = v.max(lo).min(hi).min(white).saturating_sub(black);
        (c & s) | (o & !s)
    };
    let mut x = 0;
    while x + L <= w {
        let (mut lo, mut hi) = ([u16::MAX; L], [0u16; L]);
        for row in &nb {
            let r: &[u16; L] = row[x..x + L].try_into().unwrap();
            for i in 0..L {
                lo[i] = lo[i].min(r[i]);
                hi[i] = hi[i].max(r[i]);
            }
        }
        let vv: &[u16; L] = v[x..x + L].try_into().unwrap();
        let sv: &[u16; L] = sel[x..x + L].try_into().unwrap();
        let o: &mut [u16; L] = (&mut out[x..x + L]).try_into().unwrap();
        for i in 0..L {
            o[i] = one(lo[i], hi[i], vv[i], sv[i], o[i]);
        }
        x += L;
    }
    for x in x..w {
        let (mut lo, mut hi) = (u16::MAX, 0u16);
        for row in &nb {
            lo = lo.min(row[x]);
            hi = hi.max(row[x]);
        }
        out[x] = one(lo, hi, v[x], sel[x], out[x]);
    }
}

multiversion! {
    /// `nb` holds 4, 8 or 12 rows (callers pad with repeats, which leave a minimum and a
    /// maximum unchanged), so three copies of the body cover every neighbour set.
    fn clamp_set(out: &mut [u16], v: &[u16], nb: &[&[u16]], sel: &[u16], white: u16, black: u16) {
        match nb.len() {
            4 => clamp_set_body::<4>(out, v, nb, sel, white, black),
            8 => clamp_set_body::<8>(out, v, nb, sel, white, black),
            _ => clamp_set_body::<MAX_NEIGHBOURS>(out, v, nb, sel, white, black),
        }
    }
}

/// The impulse clamp of one neighbour set with AVX2 intrinsics, for the exact set size `K`
/// (the portable body pads sets to 4, 8 or 12 rows, and with 12 LLVM keeps one bounds check
/// per row and block).
#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::L;
    use std::arch::x86_64::*;

    /// [`super::clamp_set_body`] for rows of at least L samples, in blocks of L (the last one
    /// overlapping its neighbour: it writes the same values again, since a block's outputs
    /// depend only on the inputs and on the outputs of other sets, which it keeps).
    ///
    /// `sel` repeats with the tile's period, which divides L (2 or 4 columns), so every block
    /// at a multiple of L selects the lanes of `sel[..L]`, held in a register; the overlapping
    /// last block reads its own.
    ///
    /// # Safety
    /// The CPU must have AVX2 and `out` at least L samples; the other slices are checked to
    /// hold at least `out.len()`.
    #[target_feature(enable = "avx2")]
    pub unsafe fn clamp_set<const K: usize>(
        out: &mut [u16],
        v: &[u16],
        nb: &[&[u16]],
        sel: &[u16],
        white: u16,
        black: u16,
    ) {
        let w = out.len();
        assert!(w >= L && v.len() >= w && sel.len() >= w);
        debug_assert!((0..w - L).all(|i| sel[i] == sel[i + L]));
        let rows: [*const u16; K] = std::array::from_fn(|i| nb[i][..w].as_ptr());
        let (white, black) = (
            _mm256_set1_epi16(white as i16),
            _mm256_set1_epi16(black as i16),
        );
        let load = |p: *const u16, x: usize| _mm256_loadu_si256(p.add(x) as *const __m256i);
        // In bounds: x + L <= w for every slice.
        let op = out.as_mut_ptr();
        let block = |x: usize, sel: __m256i| {
            let first = load(rows[0], x);
            let (mut lo, mut hi) = (first, first);
            for &row in &rows[1..] {
                let r = load(row, x);
                lo = _mm256_min_epu16(lo, r);
                hi = _mm256_max_epu16(hi, r);
            }
            let c = _mm256_min_epu16(_mm256_max_epu16(load(v.as_ptr(), x), lo), hi);
            let c = _mm256_subs_epu16(_mm256_min_epu16(c, white), black);
            let o = op.add(x);
            // `sel` lanes are 0xFFFF or 0: a byte blend selects whole samples.
            let r = _mm256_blendv_epi8(load(o, 0), c, sel);
            _mm256_storeu_si256(o as *mut __m256i, r);
        };
        let sel0 = load(sel.as_ptr(), 0);
        // Whole blocks before the last, then the last one ending at the end (overlapping the
        // one before unless the length is a multiple of L). The bound as `x < last`, not
        // `x + L <= len`: LLVM then keeps one counter, two instructions fewer per block.
        let last = w - L;
        let mut x = 0;
        while x < last {
            block(x, sel0);
            x += L;
        }
        block(last, load(sel.as_ptr(), last));
    }
}

/// The phase kernel's pieces with AVX2 intrinsics: rows of a 4x4-tiled mosaic de-interleaved
/// into their four column phases, the clamp of one phase row (every output of it has the same
/// neighbour set, so no lane is computed for another set and no selection is needed), and the
/// interleave of the four clamped phase rows back into a mosaic row.
#[cfg(target_arch = "x86_64")]
mod x86_phase {
    use super::{PhaseNeighbour, L, RING};
    use std::arch::x86_64::*;

    /// `ph[q * stride + i] = row[4 i + q]` for the `m = row.len() / 4` tiles of `row`, in
    /// blocks of L tiles (the last one overlapping its neighbour, writing the same values
    /// again).
    ///
    /// # Safety
    /// The CPU must have AVX2; `row.len()` is a multiple of 4 of at least `4 L`, `stride >= m`
    /// and `ph..ph + 3 stride + m` is writable.
    #[target_feature(enable = "avx2")]
    pub unsafe fn deinterleave4(row: &[u16], ph: *mut u16, stride: usize) {
        let m = row.len() / 4;
        debug_assert!(row.len() == 4 * m && m >= L);
        // Per 128-bit lane (two tiles t0, t1): words t0q0 t1q0 t0q1 t1q1 ..., so dword q holds
        // phase q of both tiles.
        let shuf = _mm256_setr_epi8(
            0, 1, 8, 9, 2, 3, 10, 11, 4, 5, 12, 13, 6, 7, 14, 15, 0, 1, 8, 9, 2, 3, 10, 11, 4, 5,
            12, 13, 6, 7, 14, 15,
        );
        // After the transposes, lane 0 holds tile pairs 0, 2, 4, 6 and lane 1 pairs 1, 3, 5, 7.
        // (LLVM recombines these shuffles into its own sequence, about 20 per 64 samples; in-lane
        // loads that need no final permute compile to the same code.)
        let order = _mm256_setr_epi32(0, 4, 1, 5, 2, 6, 3, 7);
        let src = row.as_ptr();
        let block = |i: usize| {
            let p = src.add(4 * i);
            let a: [__m256i; 4] = [0, 1, 2, 3].map(|k| {
                _mm256_shuffle_epi8(_mm256_loadu_si256(p.add(L * k) as *const __m256i), shuf)
            });
            let b_lo = _mm256_unpacklo_epi32(a[0], a[1]);
            let b_hi = _mm256_unpackhi_epi32(a[0], a[1]);
            let c_lo = _mm256_unpacklo_epi32(a[2], a[3]);
            let c_hi = _mm256_unpackhi_epi32(a[2], a[3]);
            let q = [
                _mm256_unpacklo_epi64(b_lo, c_lo),
                _mm256_unpackhi_epi64(b_lo, c_lo),
                _mm256_unpacklo_epi64(b_hi, c_hi),
                _mm256_unpackhi_epi64(b_hi, c_hi),
            ];
            for (k, q) in q.into_iter().enumerate() {
                let q = _mm256_permutevar8x32_epi32(q, order);
                _mm256_storeu_si256(ph.add(k * stride + i) as *mut __m256i, q);
            }
        };
        // Whole blocks before the last, then the last one ending at the end (overlapping the
        // one before unless the length is a multiple of L). The bound as `i < last`, not
        // `i + L <= len`: LLVM then keeps one counter, two instructions fewer per block.
        let last = m - L;
        let mut i = 0;
        while i < last {
            block(i);
            i += L;
        }
        block(last);
    }

    /// `out[4 j + q] = ph[q * m + j]` for `j` in `0..count`: the inverse of
    /// [`deinterleave4`], in blocks of L tiles (the last one overlapping its neighbour).
    ///
    /// # Safety
    /// The CPU must have AVX2; `count >= L`, `ph + q * m + j` readable and `out..out + 4
    /// count` writable for every such q, j.
    #[target_feature(enable = "avx2")]
    pub unsafe fn interleave4(ph: *const u16, m: usize, count: usize, out: *mut u16) {
        debug_assert!(count >= L);
        let block = |j: usize| {
            let p: [__m256i; 4] =
                [0, 1, 2, 3].map(|q| _mm256_loadu_si256(ph.add(q * m + j) as *const __m256i));
            // Dwords of tiles 0..3 | 8..11 (phases 0, 1 and 2, 3), and of tiles 4..7 | 12..15.
            let lo01 = _mm256_unpacklo_epi16(p[0], p[1]);
            let hi01 = _mm256_unpackhi_epi16(p[0], p[1]);
            let lo23 = _mm256_unpacklo_epi16(p[2], p[3]);
            let hi23 = _mm256_unpackhi_epi16(p[2], p[3]);
            // Whole tiles: 0, 1 | 8, 9; 2, 3 | 10, 11; 4, 5 | 12, 13; 6, 7 | 14, 15.
            let r0 = _mm256_unpacklo_epi32(lo01, lo23);
            let r1 = _mm256_unpackhi_epi32(lo01, lo23);
            let r2 = _mm256_unpacklo_epi32(hi01, hi23);
            let r3 = _mm256_unpackhi_epi32(hi01, hi23);
            let o = [
                _mm256_permute2x128_si256::<0x20>(r0, r1),
                _mm256_permute2x128_si256::<0x20>(r2, r3),
                _mm256_permute2x128_si256::<0x31>(r0, r1),
                _mm256_permute2x128_si256::<0x31>(r2, r3),
            ];
            for (k, o) in o.into_iter().enumerate() {
                _mm256_storeu_si256(out.add(4 * j + L * k) as *mut __m256i, o);
            }
        };
        // Whole blocks before the last, then the last one ending at the end (overlapping the
        // one before unless the length is a multiple of L). The bound as `j < last`, not
        // `j + L <= len`: LLVM then keeps one counter, two instructions fewer per block.
        let last = count - L;
        let mut j = 0;
        while j < last {
            block(j);
            j += L;
        }
        block(last);
    }

    /// `out[i] = min(clamp(v[i], lo, hi), white) - black` (saturating) for `i` in `0..len`,
    /// with `lo`, `hi` the least and largest of the first `K` neighbours `(d, off, s)` of
    /// `nb`, each the ring's samples from `ring + base[d] + off`: the values of
    /// `clamp_set_body` on the outputs of one set. A neighbour of shift `s = -1` lies left of
    /// the image for output 0, one of shift 1 right of it for output `len - 1`: there the
    /// kernel reads the padding, which is 0 and so leaves the largest unchanged, and sets the
    /// lane to 0xFFFF before it goes into the least (left out, as the reference leaves it out).
    ///
    /// # Safety
    /// The CPU must have AVX2; `len > L`; `nb.len() >= K`, each `d < RING`; `v` and every
    /// neighbour's samples readable for `len` samples from their pointer, and one more before
    /// (shift -1) or after (shift 1), where it holds 0; `out` writable for `len` samples.
    /// Every output keeps at least one neighbour.
    #[target_feature(enable = "avx2")]
    #[allow(clippy::too_many_arguments)]
    pub unsafe fn clamp_phase<const K: usize>(
        out: *mut u16,
        v: *const u16,
        ring: *const u16,
        base: &[usize; RING],
        nb: &[PhaseNeighbour],
        len: usize,
        white: u16,
        black: u16,
    ) {
        debug_assert!(len > L);
        assert!(nb.len() >= K);
        // A plain loop over the constant K (see `interp::x86_fma::row_ptrs`).
        let mut rows = [std::ptr::null(); K];
        let mut shifts = [0i8; K];
        for ((r, s), &(d, off, shift)) in rows.iter_mut().zip(&mut shifts).zip(nb) {
            debug_assert!((d as usize) < RING);
            // `d < RING` by construction (a row within reach).
            *r = ring.add(*base.get_unchecked(d as usize) + off);
            *s = shift;
        }
        let (white, black) = (
            _mm256_set1_epi16(white as i16),
            _mm256_set1_epi16(black as i16),
        );
        let load = |p: *const u16, i: usize| _mm256_loadu_si256(p.add(i) as *const __m256i);
        // `edge`: the lane to leave out for neighbours of shift `side` (none: `side` 0).
        let block = |i: usize, side: i8, edge: __m256i| {
            let (mut lo, mut hi) = (_mm256_set1_epi16(-1), _mm256_setzero_si256());
            for (&row, &s) in rows.iter().zip(&shifts) {
                let r = load(row, i);
                // The padding is 0: only the least needs the lane left out.
                hi = _mm256_max_epu16(hi, r);
                let r = if side != 0 && s == side {
                    _mm256_or_si256(r, edge)
                } else {
                    r
                };
                lo = _mm256_min_epu16(lo, r);
            }
            let c = _mm256_min_epu16(_mm256_max_epu16(load(v, i), lo), hi);
            let c = _mm256_subs_epu16(_mm256_min_epu16(c, white), black);
            _mm256_storeu_si256(out.add(i) as *mut __m256i, c);
        };
        let none = _mm256_setzero_si256();
        block(
            0,
            -1,
            _mm256_setr_epi16(-1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0),
        );
        // The blocks between the edge ones, the last of them overlapping its neighbour (it
        // writes the same values again); with `len <= 2 L` the two edge blocks cover the row.
        let last = len - L;
        let mut i = L;
        // `i < last - L`, not `i + L <= last`: one counter (see `deinterleave4`).
        while i < last.saturating_sub(L) {
            block(i, 0, none);
            i += L;
        }
        if i < last {
            block(last - L, 0, none);
        }
        let right = _mm256_setr_epi16(0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, -1);
        block(len - L, 1, right);
    }
}

/// The AVX2 phase kernel on output row `y`, all columns: the rows within reach de-interleaved
/// into the ring (each once per call), each of the four column phases clamped against its own
/// neighbour set, the phases interleaved into `orow`. The same values as `impulse_pixel`: the
/// same neighbours, left out where their row or column is outside the image (rows: left out
/// of the list; columns: masked lanes), and the same per-lane operations as `clamp_set`.
/// Every sample keeps a neighbour: its row is in the image, and so is one of its axial
/// neighbours along x (at most 4 away, in a row of at least [`MIN_PHASE_WIDTH`]).
///
/// # Safety
/// The CPU must have AVX2; `scratch` was made for `table` and `table.phase` is `Some` (so
/// the width is a multiple of 4 of at least [`MIN_PHASE_WIDTH`]); `orow` is a row of width.
#[cfg(target_arch = "x86_64")]
unsafe fn phase_row(
    m: &MosaicView,
    table: &ImpulseRows,
    phase: &PhaseTable,
    scratch: &mut ImpulseScratch,
    y: usize,
    orow: &mut [u16],
) {
    let (w, h) = (m.width(), m.height());
    let tiles = w / PHASE_N;
    let (stride, slot_len) = (tiles + 2, w + 2 * PHASE_N);
    assert!(scratch.ring.len() == RING * slot_len && scratch.out.len() == w && orow.len() == w);
    debug_assert_eq!(table.n, PHASE_N);
    let (white, black) = (m.white_level(), m.black_level());
    // The offset in the ring of each row within reach (`(y + d - MAX_REACH) % RING` counted
    // up from the first, without a division per row), each row de-interleaved once.
    let mut base = [0usize; RING];
    let mut slot = (y + RING - MAX_REACH) % RING;
    for (d, base) in base.iter_mut().enumerate() {
        let sy = (y + d).wrapping_sub(MAX_REACH);
        *base = slot * slot_len;
        if sy < h && scratch.slot_row[slot] != sy {
            // After the left padding tile of each phase row.
            let ph = scratch.ring.as_mut_ptr().add(*base + 1);
            x86_phase::deinterleave4(m.row(sy), ph, stride);
            scratch.slot_row[slot] = sy;
        }
        slot = if slot + 1 == RING { 0 } else { slot + 1 };
    }
    // Rows outside the image (top and bottom rows only) are left out of the lists.
    let inside = |d: u8| (y + d as usize).wrapping_sub(MAX_REACH) < h;
    let all_inside = y >= MAX_REACH && y + MAX_REACH < h;
    let ring = scratch.ring.as_ptr();
    let py = y % PHASE_N;
    for px in 0..PHASE_N {
        let list = &phase[py * PHASE_N + px];
        let kept: heapless::Vec<PhaseNeighbour, MAX_NEIGHBOURS>;
        let list: &[PhaseNeighbour] = if all_inside {
            list
        } else {
            kept = list.iter().filter(|n| inside(n.0)).copied().collect();
            &kept
        };
        debug_assert!(!list.is_empty(), "the neighbours along x are in the image");
        let v = ring.add(base[MAX_REACH] + px * stride + 1);
        let o = scratch.out.as_mut_ptr().add(px * tiles);
        macro_rules! by_count {
            ($($k:literal)*) => {
                match list.len() {
                    $($k => x86_phase::clamp_phase::<$k>(
                        o, v, ring, &base, list, tiles, white, black,
                    ),)*
                    _ => unreachable!("a neighbour set of none or more than {MAX_NEIGHBOURS}"),
                }
            };
        }
        by_count!(1 2 3 4 5 6 7 8 9 10 11 12);
    }
    x86_phase::interleave4(scratch.out.as_ptr(), tiles, tiles, orow.as_mut_ptr());
}

multiversion! {
    /// No filter: `out = min(v, white) - black` (saturating).
    fn black_row(out: &mut [u16], v: &[u16], white: u16, black: u16) {
        for (o, &v) in out.iter_mut().zip(v) {
            *o = v.min(white).saturating_sub(black);
        }
    }
}

/// Filters (or, with `filter == false`, only black-subtracts) `rows` of the mosaic into `out`.
/// `scratch` was made for `table`; its ring is emptied first unless it is a resuming one.
#[allow(clippy::too_many_arguments)]
pub fn impulse_rows(
    isa: Isa,
    m: &MosaicView,
    layout: &Layout,
    table: &ImpulseRows,
    filter: bool,
    rows: std::ops::Range<usize>,
    out: &mut [u16],
    scratch: &mut ImpulseScratch,
) {
    let (w, h) = (m.width(), m.height());
    debug_assert_eq!(table.width, w);
    let (white, black) = (m.white_level(), m.black_level());
    let r = table.reach;
    // The ring may hold rows of another mosaic (a resuming scratch: the caller's concern).
    if !scratch.keep {
        scratch.forget();
    }
    for y in rows.clone() {
        let orow = &mut out[(y - rows.start) * w..(y - rows.start + 1) * w];
        if isa == Isa::Scalar {
            for (x, o) in orow.iter_mut().enumerate() {
                *o = impulse_pixel(m, layout, filter, x, y);
            }
            continue;
        }
        if !filter {
            black_row(isa, orow, m.row(y), white, black);
            continue;
        }
        if w <= 2 * r {
            for (x, o) in orow.iter_mut().enumerate() {
                *o = impulse_pixel(m, layout, filter, x, y);
            }
            continue;
        }
        #[cfg(target_arch = "x86_64")]
        if let (Isa::Avx2, Some(phase)) = (isa.without_avx512(), &table.phase) {
            if isa.is_supported() {
                // SAFETY: AVX2 is present (checked above); `phase` is Some, so the scratch and
                // width fit the phase kernel.
                unsafe { phase_row(m, table, phase, scratch, y, orow) };
                continue;
            }
        }
        // Inside the column span every horizontal offset stays in the image; rows above or
        // below it are left out, as the reference leaves them out, so the top and bottom rows
        // run the vector kernel too.
        let span = r..w - r;
        let v = &m.row(y)[span.clone()];
        // The rows within reach, once per row (empty outside the image: left out).
        let near: [&[u16]; 2 * MAX_REACH + 1] = std::array::from_fn(|i| {
            let sy = (y + i).wrapping_sub(MAX_REACH);
            if sy < h {
                m.row(sy)
            } else {
                &[]
            }
        });
        let near_row = |dy: i8| near[(dy as isize + MAX_REACH as isize) as usize];
        for (offs, sel) in &table.sets[y % table.n] {
            let mut nb: [&[u16]; MAX_NEIGHBOURS] = [&[]; MAX_NEIGHBOURS];
            let mut k = 0;
            for (&(dx, dy), slot) in offs.iter().zip(&mut nb) {
                let row = near_row(dy);
                if !row.is_empty() {
                    let x0 = (span.start as isize + dx as isize) as usize;
                    *slot = &row[x0..x0 + span.len()];
                    k += 1;
                }
            }
            // Compact the slots of rows left out (only in the top and bottom rows).
            if k < offs.len() {
                k = 0;
                for i in 0..offs.len() {
                    if !nb[i].is_empty() {
                        nb[k] = nb[i];
                        k += 1;
                    }
                }
            }
            // No neighbour in the image: the sample is kept, which clamping to itself does.
            if k == 0 {
                nb[0] = v;
                k = 1;
            }
            let (o, s) = (&mut orow[span.clone()], &sel[span.clone()]);
            #[cfg(target_arch = "x86_64")]
            if isa.without_avx512() == Isa::Avx2 && o.len() >= L && isa.is_supported() {
                macro_rules! by_count {
                    ($($k:literal)*) => {
                        match k {
                            // SAFETY: AVX2 is present (checked above) and `o` holds a block;
                            // the kernel checks the other lengths.
                            $($k => unsafe { x86::clamp_set::<$k>(o, v, &nb[..k], s, white, black) },)*
                            _ => unreachable!("a neighbour set of more than {MAX_NEIGHBOURS} rows"),
                        }
                    };
                }
                by_count!(1 2 3 4 5 6 7 8 9 10 11 12);
                continue;
            }
            // Pad to a multiple of 4 with repeats of the first row (min and max unchanged).
            let padded = k.div_ceil(4) * 4;
            let first = nb[0];
            nb[k..padded].fill(first);
            clamp_set(isa, o, v, &nb[..padded], s, white, black);
        }
        border_columns(m, table, y, orow);
    }
}

/// The border columns of row `y`: `impulse_pixel` on the column-filtered neighbours (a row
/// outside the image is empty, so `get` leaves it out), with one white cap per output as in
/// `clamp_set_body`.
fn border_columns(m: &MosaicView, table: &ImpulseRows, y: usize, orow: &mut [u16]) {
    let h = m.height();
    let (white, black) = (m.white_level(), m.black_level());
    // The rows within reach, once per row (empty outside the image: left out). A plain loop:
    // `std::array::from_fn` is an out-of-line call here.
    let mut near: [&[u16]; RING] = [&[]; RING];
    for (i, row) in near.iter_mut().enumerate() {
        let sy = (y + i).wrapping_sub(MAX_REACH);
        if sy < h {
            *row = m.row(sy);
        }
    }
    for (x, nbs) in &table.border[y % table.n] {
        let (mut lo, mut hi, mut any) = (u16::MAX, 0u16, false);
        for &(ri, sx) in nbs {
            if let Some(&s) = near[ri as usize].get(sx) {
                (lo, hi, any) = (lo.min(s), hi.max(s), true);
            }
        }
        let v = m.row(y)[*x];
        let v = if any { v.clamp(lo, hi) } else { v };
        orow[*x] = v.min(white).saturating_sub(black);
    }
}
