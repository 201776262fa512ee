//! The default denoiser: an impulse (hot/cold pixel) filter on the raw mosaic, as camera
//! pipelines run it. Each sample is clamped to the range of its nearest same-colour
//! neighbours ([`Layout::neighbours`]): an isolated outlier is pulled back into its
//! neighbourhood's range, while a fine line or an edge, which its neighbours share, passes
//! unchanged. The same pass subtracts the black level and caps samples at the white level.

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
    /// Per row phase: the `reach` columns at each side, which the vector kernel leaves out,
    /// with their neighbours' offsets already filtered by column (as the reference leaves out
    /// neighbours outside the image), so the per-pixel loop only tests rows.
    border: Vec<Vec<BorderColumn>>,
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
        ImpulseRows {
            n,
            width,
            reach,
            sets,
            border,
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
        let mut x = 0;
        while x + L <= w {
            block(x, sel0);
            x += L;
        }
        if x < w {
            block(w - L, load(sel.as_ptr(), w - L));
        }
    }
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
#[allow(clippy::too_many_arguments)]
pub fn impulse_rows(
    isa: Isa,
    m: &MosaicView,
    layout: &Layout,
    table: &ImpulseRows,
    filter: bool,
    rows: std::ops::Range<usize>,
    out: &mut [u16],
) {
    let (w, h) = (m.width(), m.height());
    debug_assert_eq!(table.width, w);
    let (white, black) = (m.white_level(), m.black_level());
    let r = table.reach;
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
            if isa == Isa::Avx2 && o.len() >= L && isa.is_supported() {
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
        // The border columns: `impulse_pixel` on the column-filtered neighbours (a row outside
        // the image is empty, so `get` leaves it out), with one white cap per output as in
        // `clamp_set_body`.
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
}
