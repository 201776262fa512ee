//! Normalised convolution, the paper's `b(m_s(I))`: `sum(k * masked) / sum(k * mask)` with the
//! separable integer tent of the class (see [`Layout`]), on u16 samples with integer sums and an
//! f32 reciprocal ([`normalise_f32`]), so the result is the same on every CPU.
//!
//! At the image border the same formula runs with clamped coordinates (never reading outside
//! the plane); where a clamped window holds no sample of the class, the nearest sample is used.
//! The fast path runs two vectorised passes per row (horizontal tent into a ring of rows; then
//! vertical tent, normalise and keep-own-sites in one pass) over the full width: the border's
//! clamped windows only change the normalisation sum, which is precomputed per column for the
//! top and bottom rows and per tile phase inside ([`ClassRows`]). [`Isa::Scalar`] runs the
//! per-pixel reference [`normconv_pixel`].
//!
//! Where no horizontal sum can pass 65535 (12-bit data: always), the horizontal pass adds in
//! u16 lanes, with AVX2 intrinsics on x86_64 ([`narrow_sums`]); the vertical kernels are
//! compiled per count of live window rows, so their loops carry no bounds checks. Both give
//! the same bits as the u32 arithmetic of the reference.
//!
//! The ring rows hold the horizontal sums as f32: every sum of the fast kernels is a whole
//! number below 2^24 (at most 65535 x 256), so each f32 product and sum of the vertical pass is
//! exact, the same number as in u32, and goes into the f32 normalisation without a conversion.
//! With AVX2 and FMA, the vertical passes (`x86_fma`) add each window row with one FMA (exact
//! for the same reason); elsewhere the portable bodies multiply and add.

use super::layout::{normalise_f32, normalise_sum_i32, normalise_whole, recip_of, Layout, Tent};
use super::ratio::{ratio_pixel, ratio_whole};
use super::rows::{Rows, SampleRows};
use super::simd::multiversion;
use crate::cfa::{CfaTile, Channel};
use crate::isa::Isa;
use std::ops::Range;

/// The reference: normalised convolution of the `c` sites of `src` at (x, y).
pub fn normconv_pixel<S: SampleRows + ?Sized>(
    src: &S,
    tile: &CfaTile,
    c: Channel,
    tent: Tent,
    x: usize,
    y: usize,
) -> u16 {
    let (num, den) = window_sums(Some(src), src.width(), src.height(), tile, c, tent, x, y);
    if den == 0 {
        return nearest_sample(src, tile, c, x, y);
    }
    normalise_f32(num, recip_of(den))
}

/// `(sum k * sample, sum k)` over the `c` sites of the clamped window at (x, y); with `src`
/// `None` only the weight sum (the normalisation) is computed.
#[allow(clippy::too_many_arguments)]
fn window_sums<S: SampleRows + ?Sized>(
    src: Option<&S>,
    width: usize,
    height: usize,
    tile: &CfaTile,
    c: Channel,
    tent: Tent,
    x: usize,
    y: usize,
) -> (u32, u32) {
    let (w, h) = (width as isize, height as isize);
    let r = tent.reach();
    let (mut num, mut den) = (0u32, 0u32);
    for dy in -r..=r {
        let sy = (y as isize + dy).clamp(0, h - 1) as usize;
        for dx in -r..=r {
            let sx = (x as isize + dx).clamp(0, w - 1) as usize;
            if tile.channel_at(sx, sy) == c {
                let k = tent.weight(dx) * tent.weight(dy);
                if let Some(src) = src {
                    num += k * src.row(sy)[sx] as u32;
                }
                den += k;
            }
        }
    }
    (num, den)
}

/// The value of the nearest `c` site (growing square rings), for border pixels whose clamped
/// window holds none; 0 if the plane has no such site at all.
fn nearest_sample<S: SampleRows + ?Sized>(
    src: &S,
    tile: &CfaTile,
    c: Channel,
    x: usize,
    y: usize,
) -> u16 {
    let (w, h) = (src.width() as isize, src.height() as isize);
    for ring in 1..w.max(h) {
        for dy in -ring..=ring {
            for dx in -ring..=ring {
                if dx.abs() != ring && dy.abs() != ring {
                    continue;
                }
                let (sx, sy) = (x as isize + dx, y as isize + dy);
                if (0..w).contains(&sx)
                    && (0..h).contains(&sy)
                    && tile.channel_at(sx as usize, sy as usize) == c
                {
                    return src.row(sy as usize)[sx as usize];
                }
            }
        }
    }
    0
}

/// Per-worker scratch of the fast kernel, sized once: a ring of horizontal tent sums, one row
/// per source row of the current vertical window.
pub struct InterpScratch {
    ring: usize,
    hsum: Vec<f32>,
    /// A second ring for the fused colour restore (sums of `P_high` at the colour's sites).
    hsum_p: Vec<f32>,
    /// Whether each ring row holds any site of the class.
    live: Vec<bool>,
    /// The source row whose sums each ring row holds (`usize::MAX`: none).
    held: Vec<usize>,
    /// Whether a call goes on from the rows the last one left in the ring (see
    /// [`InterpScratch::resuming`]); otherwise every call starts from an empty ring.
    keep: bool,
}

impl InterpScratch {
    /// Scratch for rows of `width` and tents of up to `max_reach`.
    pub fn new(width: usize, max_reach: usize) -> Self {
        let ring = 2 * max_reach + 1;
        InterpScratch {
            ring,
            hsum: vec![0.0; ring * width],
            hsum_p: vec![0.0; ring * width],
            live: vec![false; ring],
            held: vec![usize::MAX; ring],
            keep: false,
        }
    }

    /// Scratch of one class whose calls go on from the ring the last call left: for bands of
    /// one plane in order, where a band's first rows' sums are the last band's final ones (so
    /// they are not summed again). The caller must [`forget`](Self::forget) the ring whenever
    /// the sources, the class or the kernel change (each frame).
    pub fn resuming(width: usize, max_reach: usize) -> Self {
        InterpScratch {
            keep: true,
            ..InterpScratch::new(width, max_reach)
        }
    }

    /// Empties the ring.
    pub fn forget(&mut self) {
        self.held.fill(usize::MAX);
    }
}

/// Largest tent reach with a vectorised kernel (reach 1-3: radius 2-4, every 2x2 and 4x4 tile
/// with at least one site per class and tile); sparser classes run the per-pixel reference.
const MAX_FAST_REACH: usize = 3;

/// Plane-wide tables of one channel class, made once per geometry: the class mask of each row
/// phase (0xFFFF at sites, 0 elsewhere) and the reciprocal normalisation of every column for
/// the `reach` top rows, the `reach` bottom rows and each interior row phase.
struct ClassTable {
    mask: Vec<u16>,
    recip: Vec<f32>,
    /// Per recip row: columns whose clamped window holds no site (use the nearest sample).
    empty: Vec<Vec<usize>>,
}

/// The [`ClassTable`]s of all four channels for one geometry.
pub struct ClassRows {
    n: usize,
    width: usize,
    height: usize,
    classes: [ClassTable; 4],
}

impl ClassRows {
    pub fn new(layout: &Layout, width: usize, height: usize) -> Self {
        let n = layout.n();
        let classes = Channel::ALL.map(|c| {
            let tent = layout.tents[c.index()];
            let r = tent.reach() as usize;
            let mut mask = vec![0u16; n * width];
            for py in 0..n {
                for x in 0..width {
                    if layout.tile.channel_at(x, py) == c {
                        mask[py * width + x] = 0xFFFF;
                    }
                }
            }
            let keys = 2 * r + n;
            let mut recip = vec![0f32; keys * width];
            let mut empty = vec![Vec::new(); keys];
            for key in 0..keys {
                // A row this key stands for (interior phases: any interior row of that phase).
                let y = if key < r {
                    Some(key)
                } else if key < 2 * r {
                    height.checked_sub(2 * r - key)
                } else {
                    (r..height.saturating_sub(r)).find(|y| y % n == key - 2 * r)
                };
                let Some(y) = y.filter(|&y| y < height) else {
                    continue;
                };
                for x in 0..width {
                    let (_, den) =
                        window_sums::<Rows>(None, width, height, &layout.tile, c, tent, x, y);
                    if den == 0 {
                        empty[key].push(x);
                    } else {
                        recip[key * width + x] = recip_of(den);
                    }
                }
            }
            ClassTable { mask, recip, empty }
        });
        ClassRows {
            n,
            width,
            height,
            classes,
        }
    }
    /// Whether row `y` holds any site of class `c`.
    fn row_has_sites(&self, c: Channel, y: usize) -> bool {
        self.mask(c, y).iter().take(self.n).any(|&m| m != 0)
    }
    fn mask(&self, c: Channel, y: usize) -> &[u16] {
        let base = (y % self.n) * self.width;
        &self.classes[c.index()].mask[base..base + self.width]
    }
    /// The recip row index for output row y of a class with tent reach r.
    fn key(&self, r: usize, y: usize) -> usize {
        if y < r {
            y
        } else if y + r >= self.height {
            2 * r - (self.height - y)
        } else {
            2 * r + y % self.n
        }
    }
    fn recip(&self, c: Channel, key: usize) -> &[f32] {
        &self.classes[c.index()].recip[key * self.width..(key + 1) * self.width]
    }
    fn empty(&self, c: Channel, key: usize) -> &[usize] {
        &self.classes[c.index()].empty[key]
    }
}

/// Lanes per block: 16 u16 fill one AVX2 register, two SSE/NEON registers. Fixed-size blocks
/// keep the accumulators in vector registers (a plain sliding-window loop is turned into a
/// scalar recurrence by the optimiser instead).
const L: usize = 16;

/// One pass: `out[x] = sum_d (R + 1 - |d|) * m[clamp(x + d - R)]` with `m = src & mask`.
///
/// With `NARROW` the interior blocks add in u16 lanes (twice the lanes of u32 per instruction,
/// no widening per tap) and widen once at the store. The caller selects it only where no sum
/// can pass 65535 (see [`narrow_sums`]): then the u16 sum is the exact sum and the output the
/// same bits as the u32 path.
#[inline(always)]
fn hsum_fixed<const R: usize, const NARROW: bool>(src: &[u16], mask: &[u16], out: &mut [f32]) {
    let w = src.len();
    // Slices of one known length, so the block loops below carry no bounds checks.
    let (mask, out) = (&mask[..w], &mut out[..w]);
    let n = w - 2 * R;
    let mut x = 0;
    // Blocks of 2L u16 lanes (fewer instructions than blocks of L in measurement). LLVM computes
    // them in 128-bit registers, native on SSE4.1 and NEON; AVX2 runs `x86::hsum16_blocks`.
    while NARROW && x + 2 * L <= n {
        let (s, m) = (&src[x..x + 2 * L + 2 * R], &mask[x..x + 2 * L + 2 * R]);
        let o: &mut [f32; 2 * L] = (&mut out[R + x..R + x + 2 * L]).try_into().unwrap();
        let mut acc = [0u16; 2 * L];
        for d in 0..=2 * R {
            let k = (R + 1 - d.abs_diff(R)) as u16;
            let sv: &[u16; 2 * L] = s[d..d + 2 * L].try_into().unwrap();
            let mv: &[u16; 2 * L] = m[d..d + 2 * L].try_into().unwrap();
            for i in 0..2 * L {
                acc[i] = acc[i].wrapping_add(k.wrapping_mul(sv[i] & mv[i]));
            }
        }
        for i in 0..2 * L {
            o[i] = acc[i] as f32;
        }
        x += 2 * L;
    }
    while x + L <= n {
        let (s, m) = (&src[x..x + L + 2 * R], &mask[x..x + L + 2 * R]);
        let o: &mut [f32; L] = (&mut out[R + x..R + x + L]).try_into().unwrap();
        let mut acc = [0u32; L];
        for d in 0..=2 * R {
            let k = (R + 1 - d.abs_diff(R)) as u32;
            let sv: &[u16; L] = s[d..d + L].try_into().unwrap();
            let mv: &[u16; L] = m[d..d + L].try_into().unwrap();
            for i in 0..L {
                acc[i] += k * (sv[i] & mv[i]) as u32;
            }
        }
        for i in 0..L {
            // Below 2^24 (at most 65535 x 16), so signed and exact in f32.
            o[i] = (acc[i] as i32) as f32;
        }
        x += L;
    }
    hsum_tail::<R>(src, mask, out, x);
}

/// The outputs `R + x..w - R` (the interior past the blocks), then the clamped border columns.
///
/// The border loops run over compile-time ranges on slices of a compile-time length, so every
/// clamped index is a constant (a loop with the clamp computed per tap cost 2.3 instructions
/// per pixel of the frame: 13 per tap, 8 to 20 taps per row and source).
#[inline(always)]
// The output index also places the taps (sample `xo + d - R`), so it stays a range loop.
#[allow(clippy::needless_range_loop)]
fn hsum_tail<const R: usize>(src: &[u16], mask: &[u16], out: &mut [f32], x: usize) {
    let w = src.len();
    let k = |d: usize| (R + 1 - d.abs_diff(R)) as u32;
    for xo in R + x..w - R {
        let mut a = 0u32;
        for d in 0..=2 * R {
            let sx = xo + d - R;
            a += k(d) * (src[sx] & mask[sx]) as u32;
        }
        // Below 2^24 (at most 65535 x 16), so exact in f32.
        out[xo] = a as f32;
    }
    // The 2R samples at each end (w > 2R: the fast kernels run only then).
    let (ls, lm) = (&src[..2 * R], &mask[..2 * R]);
    let (rs, rm) = (&src[w - 2 * R..], &mask[w - 2 * R..w]);
    for xo in 0..R {
        let mut a = 0u32;
        for d in 0..=2 * R {
            // Sample xo + d - R, clamped at column 0.
            let i = (xo + d).saturating_sub(R);
            a += k(d) * (ls[i] & lm[i]) as u32;
        }
        out[xo] = a as f32;
    }
    for j in 0..R {
        let mut a = 0u32;
        for d in 0..=2 * R {
            // Sample w - R + j + d - R, clamped at column w - 1, counted from w - 2R.
            let i = (j + d).min(2 * R - 1);
            a += k(d) * (rs[i] & rm[i]) as u32;
        }
        out[w - R + j] = a as f32;
    }
}

/// Whether horizontal tent sums of reach `r` over samples of at most `max` always fit in u16:
/// a sum is at most `max` times the whole kernel's weight `(r + 1)^2`. True for 12-bit data at
/// every reach the fast kernels run (4095 x 16 = 65520), and for 14-bit data at reach 1.
fn narrow_sums(r: usize, max: u16) -> bool {
    max as usize * (r + 1) * (r + 1) <= u16::MAX as usize
}

/// The most rows a vertical window holds (reach 3).
const MAX_WINDOW: usize = 2 * MAX_FAST_REACH + 1;

/// One pass over the row: the vertical tent as `sum k * row` over the window's `N` live rows
/// (rows holding no site of the class are all zero and left out: for R and B of the sparse
/// tile, half of them), normalised by `recip`, with the class's own samples kept where
/// `mask & keep_all` is set. `N` is a compile-time count for the reasons of [`restore_body`].
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn vfinish_body<const KEEP: bool, const N: usize>(
    rows: &[&[f32]],
    weights: &[f32],
    recip: &[f32],
    mask: &[u16],
    keep_all: u16,
    own: &[u16],
    out: &mut [u16],
) {
    let w = out.len();
    let rows: [&[f32]; N] = std::array::from_fn(|i| &rows[i][..w]);
    let k: [f32; N] = std::array::from_fn(|i| weights[i]);
    let (recip, mask, own) = (&recip[..w], &mask[..w], &own[..w]);
    // A plain per-pixel loop: with `N` fixed it is a pure map over contiguous lanes, which the
    // loop vectoriser handles (in 16-lane blocks it vectorised across blocks with gathers).
    #[allow(clippy::needless_range_loop)]
    for x in 0..w {
        // Whole numbers below 2^24: every f32 product and sum is exact, as in u32.
        let a: f32 = rows.iter().zip(&k).map(|(row, &k)| k * row[x]).sum();
        let q = normalise_sum_i32(a, recip[x]) as u16;
        out[x] = if KEEP {
            let m = mask[x] & keep_all;
            (q & !m) | (own[x] & m)
        } else {
            q
        };
    }
}

/// The window counts the row kernels are compiled for: `0..=MAX_WINDOW` (the `match` arms of
/// [`vfinish`] and [`restore_row`] list them).
const _: () = assert!(MAX_WINDOW == 7);

multiversion! {
    fn vfinish_portable(
        rows: &[&[f32]],
        weights: &[f32],
        recip: &[f32],
        mask: &[u16],
        keep_all: u16,
        own: &[u16],
        out: &mut [u16],
    ) {
        let n = rows.len().min(weights.len());
        macro_rules! by_count {
            ($keep:literal, $($n:literal)*) => {
                match n {
                    $($n => vfinish_body::<$keep, $n>(rows, weights, recip, mask, keep_all, own, out),)*
                    _ => unreachable!("a window of more than {MAX_WINDOW} rows"),
                }
            };
        }
        if keep_all != 0 {
            by_count!(true, 0 1 2 3 4 5 6 7)
        } else {
            by_count!(false, 0 1 2 3 4 5 6 7)
        }
    }
}

/// The vertical pass of [`normconv_rows`]: with AVX2 and FMA the intrinsics kernel
/// ([`x86_fma::vfinish_blocks`]), elsewhere (and for rows narrower than a block) the portable
/// body.
#[allow(clippy::too_many_arguments)]
fn vfinish(
    isa: Isa,
    rows: &[&[f32]],
    weights: &[f32],
    recip: &[f32],
    mask: &[u16],
    keep_all: u16,
    own: &[u16],
    out: &mut [u16],
) {
    #[cfg(target_arch = "x86_64")]
    if isa.without_avx512() == Isa::Avx2
        && out.len() >= L
        && isa.is_supported()
        && std::arch::is_x86_feature_detected!("fma")
    {
        let n = rows.len().min(weights.len());
        macro_rules! by_count {
            ($keep:literal, $($n:literal)*) => {
                match n {
                    // SAFETY: AVX2 and FMA are present (checked above); the kernel checks its
                    // own bounds.
                    $($n => unsafe {
                        x86_fma::vfinish_blocks::<$keep, $n>(
                            rows, weights, recip, mask, own, out,
                        )
                    },)*
                    _ => unreachable!("a window of more than {MAX_WINDOW} rows"),
                }
            };
        }
        if keep_all != 0 {
            by_count!(true, 0 1 2 3 4 5 6 7)
        } else {
            by_count!(false, 0 1 2 3 4 5 6 7)
        }
        return;
    }
    vfinish_portable(isa, rows, weights, recip, mask, keep_all, own, out)
}

multiversion! {
    fn hsum_r1(src: &[u16], mask: &[u16], out: &mut [f32]) { hsum_fixed::<1, false>(src, mask, out) }
}
multiversion! {
    fn hsum_r2(src: &[u16], mask: &[u16], out: &mut [f32]) { hsum_fixed::<2, false>(src, mask, out) }
}
multiversion! {
    fn hsum_r3(src: &[u16], mask: &[u16], out: &mut [f32]) { hsum_fixed::<3, false>(src, mask, out) }
}
multiversion! {
    fn hsum16_r1(src: &[u16], mask: &[u16], out: &mut [f32]) { hsum_fixed::<1, true>(src, mask, out) }
}
multiversion! {
    fn hsum16_r2(src: &[u16], mask: &[u16], out: &mut [f32]) { hsum_fixed::<2, true>(src, mask, out) }
}
multiversion! {
    fn hsum16_r3(src: &[u16], mask: &[u16], out: &mut [f32]) { hsum_fixed::<3, true>(src, mask, out) }
}

/// The u16 horizontal sums with AVX2 intrinsics: LLVM vectorises the portable body (above) in
/// 128-bit halves, because of the widening store; a whole 256-bit register of u16 per tap and
/// one widening per block take about half the instructions.
#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{L, MAX_WINDOW};
    use std::arch::x86_64::*;

    /// The interior of `hsum_fixed::<R, true>` in blocks of L outputs `out[R + x..R + x + L]`
    /// (the last one overlapping its neighbour); returns the first `x` not done, `n` unless the
    /// row is narrower than a block (the portable tail then finishes the row).
    ///
    /// `mask` repeats with a period that divides L (a class mask of a 2x2 or 4x4 tile), so at
    /// every block start that is a multiple of L the tap `d` sees the same mask lanes
    /// `mask[d..d + L]`: each tap's weight times its mask is one register made before the loop,
    /// and a tap costs one multiply (or, at weight 1, one AND) on the loaded samples and one add
    /// instead of a load, an AND, a multiply and an add. The last, overlapping block starts
    /// anywhere and reads its masks from memory.
    ///
    /// # Safety
    /// The CPU must have AVX2. The slices may have any lengths: the loop bound keeps every load
    /// and store inside the shortest of them.
    #[target_feature(enable = "avx2")]
    pub unsafe fn hsum16_blocks<const R: usize>(
        src: &[u16],
        mask: &[u16],
        out: &mut [f32],
    ) -> usize {
        let w = src.len().min(mask.len()).min(out.len());
        let n = w.saturating_sub(2 * R);
        if n < L {
            return 0;
        }
        debug_assert!((0..w - L).all(|i| mask[i] == mask[i + L]));
        // One block of outputs `R + x..R + x + L` from its taps' weighted masks `kd`.
        #[inline(always)]
        unsafe fn block<const R: usize>(src: *const u16, kd: &[__m256i], o: *mut f32) {
            let mut acc = _mm256_setzero_si256();
            for (d, &kd) in kd.iter().enumerate().take(2 * R + 1) {
                let s = _mm256_loadu_si256(src.add(d) as *const __m256i);
                // Weight 1: the AND alone; otherwise the multiply by weight-or-zero masks too.
                let v = if R + 1 - d.abs_diff(R) == 1 {
                    _mm256_and_si256(s, kd)
                } else {
                    _mm256_mullo_epi16(s, kd)
                };
                acc = _mm256_add_epi16(acc, v);
            }
            let lo = _mm256_cvtepu16_epi32(_mm256_castsi256_si128(acc));
            let hi = _mm256_cvtepu16_epi32(_mm256_extracti128_si256::<1>(acc));
            _mm256_storeu_ps(o, _mm256_cvtepi32_ps(lo));
            _mm256_storeu_ps(o.add(L / 2), _mm256_cvtepi32_ps(hi));
        }
        // The tap registers at mask offset `x`: the mask itself at weight 1, else `k & mask`
        // (mask lanes are 0xFFFF or 0).
        let taps = |x: usize| -> [__m256i; MAX_WINDOW] {
            let mut kd = [_mm256_setzero_si256(); MAX_WINDOW];
            for (d, kd) in kd.iter_mut().enumerate().take(2 * R + 1) {
                let k = (R + 1 - d.abs_diff(R)) as i16;
                let m = _mm256_loadu_si256(mask.as_ptr().add(x + d) as *const __m256i);
                *kd = if k == 1 {
                    m
                } else {
                    _mm256_and_si256(m, _mm256_set1_epi16(k))
                };
            }
            kd
        };
        let kd = taps(0);
        let last = n - L;
        let mut x = 0;
        // In bounds: x + d + L <= n + 2R = w for every tap d, and R + x + L <= w. The bound as
        // `x < last`, not `x + L <= n`: one counter, two instructions fewer per block.
        while x < last {
            block::<R>(src.as_ptr().add(x), &kd, out.as_mut_ptr().add(R + x));
            x += L;
        }
        // The last block ends at n (rewriting a few outputs with the same values) instead of
        // a scalar tail.
        block::<R>(
            src.as_ptr().add(last),
            &taps(last),
            out.as_mut_ptr().add(R + last),
        );
        n
    }
}

/// The horizontal tent pass for reach `r` (1..=3), in u16 lanes when `narrow` (only where
/// [`narrow_sums`] holds for the samples of `src`).
fn hsum(isa: Isa, r: usize, narrow: bool, src: &[u16], mask: &[u16], out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if narrow && isa.without_avx512() == Isa::Avx2 && isa.is_supported() {
        // SAFETY: AVX2 is present (checked above); the kernel checks its own bounds.
        let x = unsafe {
            match r {
                1 => x86::hsum16_blocks::<1>(src, mask, out),
                2 => x86::hsum16_blocks::<2>(src, mask, out),
                _ => x86::hsum16_blocks::<3>(src, mask, out),
            }
        };
        match r {
            1 => hsum_tail::<1>(src, mask, out, x),
            2 => hsum_tail::<2>(src, mask, out, x),
            _ => hsum_tail::<3>(src, mask, out, x),
        }
        return;
    }
    match (r, narrow) {
        (1, false) => hsum_r1(isa, src, mask, out),
        (2, false) => hsum_r2(isa, src, mask, out),
        (_, false) => hsum_r3(isa, src, mask, out),
        (1, true) => hsum16_r1(isa, src, mask, out),
        (2, true) => hsum16_r2(isa, src, mask, out),
        (_, true) => hsum16_r3(isa, src, mask, out),
    }
}

/// The vertical window of one output row: the live rows of the ring of each source (rows
/// without sites of the class are all zero and left out) and their tent weights.
struct Window<'a> {
    rows: [[&'a [f32]; MAX_WINDOW]; 2],
    weights: [f32; MAX_WINDOW],
    live: usize,
}

/// Finishes one output row from its window: `(window, normalisation key, y, output row)`.
type FinishRow<'f> = &'f dyn Fn(&Window, usize, usize, &mut [u16]);

/// The row loop of both fast kernels. For each output row it fills the ring(s) of horizontal
/// sums of `sources` (the second optional) up to row `y + r`, hands the window to `finish`
/// with the row's normalisation key, and fixes up the columns whose clamped window holds no
/// site. [`Isa::Scalar`], and tents the vector kernels do not cover, run `pixel` instead.
/// `max` bounds every sample of the sources (it selects the u16 horizontal sums).
#[allow(clippy::too_many_arguments)]
fn drive_rows(
    isa: Isa,
    table: &ClassRows,
    c: Channel,
    tent: Tent,
    sources: [Option<&Rows>; 2],
    max: u16,
    rows: Range<usize>,
    out: &mut [u16],
    scratch: &mut InterpScratch,
    pixel: &dyn Fn(usize, usize) -> u16,
    finish: FinishRow,
) {
    let Some(first) = sources[0] else { return };
    let (w, h) = (first.width(), first.height());
    let r = tent.reach() as usize;
    let ring = scratch.ring;
    let fast =
        isa != Isa::Scalar && w > 2 * r && (1..=MAX_FAST_REACH).contains(&r) && r <= ring / 2;
    if !fast {
        for y in rows.clone() {
            let orow = &mut out[(y - rows.start) * w..(y - rows.start + 1) * w];
            for (x, o) in orow.iter_mut().enumerate() {
                *o = pixel(x, y);
            }
        }
        return;
    }
    let narrow = narrow_sums(r, max);
    assert!(scratch.hsum.len() >= ring * w && scratch.hsum_p.len() >= ring * w);
    // The tent weights of the window's rows, once (at most MAX_WINDOW: `fast` holds).
    let mut weights_all = [0f32; MAX_WINDOW];
    for (i, k) in weights_all.iter_mut().enumerate().take(2 * r + 1) {
        *k = tent.weight(i as isize - r as isize) as f32;
    }
    let weights = &weights_all[..2 * r + 1];
    // The next source row whose horizontal sums go into the ring.
    let mut next = rows.start.saturating_sub(r);
    if !scratch.keep {
        scratch.forget();
    }
    for y in rows.clone() {
        while next <= (y + r).min(h - 1) {
            let slot = next % ring;
            // Already there from the last call (a resuming scratch only).
            if scratch.held[slot] == next {
                next += 1;
                continue;
            }
            scratch.held[slot] = next;
            let live = table.row_has_sites(c, next);
            scratch.live[slot] = live;
            if live {
                let m = table.mask(c, next);
                let rings = [&mut scratch.hsum, &mut scratch.hsum_p];
                for (src, hs) in sources.iter().zip(rings) {
                    if let Some(src) = src {
                        hsum(
                            isa,
                            r,
                            narrow,
                            src.row(next),
                            m,
                            &mut hs[slot * w..(slot + 1) * w],
                        );
                    }
                }
            }
            next += 1;
        }
        let mut win = Window {
            rows: [[&[]; MAX_WINDOW]; 2],
            weights: [0.0; MAX_WINDOW],
            live: 0,
        };
        // Inside the image the window's rows are `y - r..=y + r`, in consecutive ring slots
        // from `(y - r) % ring`, counted up without a division per row; near the top and
        // bottom the rows are clamped into the image.
        let inside = y >= r && y + r < h;
        let mut next_slot = if inside { (y - r) % ring } else { 0 };
        for (i, &k) in weights.iter().enumerate() {
            let slot = if inside {
                let s = next_slot;
                next_slot = if s + 1 == ring { 0 } else { s + 1 };
                s
            } else {
                (y + i).saturating_sub(r).min(h - 1) % ring
            };
            if scratch.live[slot] {
                let rows = slot * w..(slot + 1) * w;
                // SAFETY: `slot < ring` and both rings hold `ring * w` sums (`InterpScratch`
                // sizes them for `ring` rows of this width: checked before the row loop).
                let (a, b) = unsafe {
                    let (a, b) = (&scratch.hsum, &scratch.hsum_p);
                    (a.get_unchecked(rows.clone()), b.get_unchecked(rows))
                };
                win.rows[0][win.live] = a;
                win.rows[1][win.live] = b;
                win.weights[win.live] = k;
                win.live += 1;
            }
        }
        let key = table.key(r, y);
        let orow = &mut out[(y - rows.start) * w..(y - rows.start + 1) * w];
        finish(&win, key, y, orow);
        for &x in table.empty(c, key) {
            orow[x] = pixel(x, y);
        }
    }
}

/// Interpolates class `c` of `src` for output `rows` into `out` (those rows, row-major).
/// With `keep_sites`, the class's own sites keep their sample (P_highres); otherwise every
/// pixel is the normalised convolution (C_lowres, P_c,lowres). No sample of `src` exceeds `max`.
#[allow(clippy::too_many_arguments)]
pub fn normconv_rows(
    isa: Isa,
    layout: &Layout,
    table: &ClassRows,
    c: Channel,
    src: Rows,
    max: u16,
    rows: Range<usize>,
    keep_sites: bool,
    out: &mut [u16],
    scratch: &mut InterpScratch,
) {
    let tile = &layout.tile;
    let tent = layout.tents[c.index()];
    let pixel = |x: usize, y: usize| {
        if keep_sites && tile.channel_at(x, y) == c {
            src.row(y)[x]
        } else {
            normconv_pixel(&src, tile, c, tent, x, y)
        }
    };
    let keep_all = if keep_sites { 0xFFFF } else { 0 };
    let finish = |win: &Window, key: usize, y: usize, orow: &mut [u16]| {
        let (rows, weights) = (&win.rows[0][..win.live], &win.weights[..win.live]);
        let (recip, mask, own) = (table.recip(c, key), table.mask(c, y), src.row(y));
        vfinish(isa, rows, weights, recip, mask, keep_all, own, orow);
    };
    let sources = [Some(&src), None];
    drive_rows(
        isa, table, c, tent, sources, max, rows, out, scratch, &pixel, &finish,
    );
}

/// The fused colour restore: `sum k * a` and `sum k * b` over the `N` live rows of two windows
/// with the same weights, each normalised (`C_low`, `P_c,low`), then the ratio with `p`
/// (P_high). `N` is a compile-time count so the row pointers and weights stay in registers and
/// the block loop carries no bounds checks. The sums are whole numbers below 2^24, so exact in
/// f32 as in u32; the quotients stay whole numbers in f32 lanes into the ratio
/// ([`normalise_whole`], [`ratio_whole`]: the same values as the u16 reference functions).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn restore_body<const N: usize>(
    rows_a: &[&[f32]],
    rows_b: &[&[f32]],
    weights: &[f32],
    recip: &[f32],
    p: &[u16],
    floor: u16,
    max: u16,
    out: &mut [u16],
) {
    let w = out.len();
    let ra: [&[f32]; N] = std::array::from_fn(|i| &rows_a[i][..w]);
    let rb: [&[f32]; N] = std::array::from_fn(|i| &rows_b[i][..w]);
    let k: [f32; N] = std::array::from_fn(|i| weights[i]);
    let (recip, p) = (&recip[..w], &p[..w]);
    let lane = |a: f32, b: f32, rc: f32, p: u16| {
        let (cl, pcl) = (normalise_whole(a, rc), normalise_whole(b, rc));
        ratio_whole(p, pcl, cl, floor, max) as u16
    };
    let mut x = 0;
    while x + L <= w {
        let (mut a, mut b) = ([0f32; L], [0f32; L]);
        for ((rowa, rowb), &k) in ra.iter().zip(&rb).zip(&k) {
            let va: &[f32; L] = rowa[x..x + L].try_into().unwrap();
            let vb: &[f32; L] = rowb[x..x + L].try_into().unwrap();
            for i in 0..L {
                a[i] += k * va[i];
                b[i] += k * vb[i];
            }
        }
        let rc: &[f32; L] = recip[x..x + L].try_into().unwrap();
        let pv: &[u16; L] = p[x..x + L].try_into().unwrap();
        let o: &mut [u16; L] = (&mut out[x..x + L]).try_into().unwrap();
        for i in 0..L {
            o[i] = lane(a[i], b[i], rc[i], pv[i]);
        }
        x += L;
        // The row's last partial block as one whole block ending at w: it rewrites a few
        // outputs with the same values (they depend on the inputs only), instead of a scalar
        // tail of up to L - 1 pixels per row.
        if x < w && x + L > w {
            x = w - L;
        }
    }
    for x in x..w {
        let (mut a, mut b) = (0f32, 0f32);
        for ((rowa, rowb), &k) in ra.iter().zip(&rb).zip(&k) {
            a += k * rowa[x];
            b += k * rowb[x];
        }
        out[x] = lane(a, b, recip[x], p[x]);
    }
}

multiversion! {
    /// One row of the fused restore; the windows hold at most [`MAX_WINDOW`] live rows.
    fn restore_row_portable(
        rows_a: &[&[f32]],
        rows_b: &[&[f32]],
        weights: &[f32],
        recip: &[f32],
        p: &[u16],
        floor: u16,
        max: u16,
        out: &mut [u16],
    ) {
        let n = rows_a.len().min(rows_b.len()).min(weights.len());
        macro_rules! by_count {
            ($($n:literal)*) => {
                match n {
                    $($n => restore_body::<$n>(rows_a, rows_b, weights, recip, p, floor, max, out),)*
                    _ => unreachable!("a window of more than {MAX_WINDOW} rows"),
                }
            };
        }
        by_count!(0 1 2 3 4 5 6 7)
    }
}

/// One row of the fused restore: with AVX2 and FMA the intrinsics kernel
/// ([`x86_fma::restore_blocks`]), elsewhere (and for rows narrower than a block) the
/// portable body.
#[allow(clippy::too_many_arguments)]
fn restore_row(
    isa: Isa,
    rows_a: &[&[f32]],
    rows_b: &[&[f32]],
    weights: &[f32],
    recip: &[f32],
    p: &[u16],
    floor: u16,
    max: u16,
    out: &mut [u16],
) {
    #[cfg(target_arch = "x86_64")]
    if isa.without_avx512() == Isa::Avx2
        && out.len() >= L
        && isa.is_supported()
        && std::arch::is_x86_feature_detected!("fma")
    {
        let n = rows_a.len().min(rows_b.len()).min(weights.len());
        macro_rules! by_count {
            ($($n:literal)*) => {
                match n {
                    // SAFETY: AVX2 and FMA are present (checked above); the kernel checks its
                    // own bounds.
                    $($n => unsafe {
                        x86_fma::restore_blocks::<$n>(
                            rows_a, rows_b, weights, recip, p, floor, max, out,
                        )
                    },)*
                    _ => unreachable!("a window of more than {MAX_WINDOW} rows"),
                }
            };
        }
        by_count!(0 1 2 3 4 5 6 7);
        return;
    }
    restore_row_portable(isa, rows_a, rows_b, weights, recip, p, floor, max, out)
}

/// The fused restore with AVX2 and FMA intrinsics. The portable body compiles to a multiply
/// and an add per row and sum, one pack per 8 lanes and no FMA (the `avx2` copy of
/// [`multiversion!`] has no FMA feature); here each row is one FMA on its loaded sums (exact:
/// whole numbers below 2^24, the same value as the separate multiply and add) and 16 lanes
/// pack to u16 in one instruction. The normalisation's multiply and add stay two roundings, as
/// in the reference.
#[cfg(target_arch = "x86_64")]
mod x86_fma {
    use super::L;
    use std::arch::x86_64::*;

    /// The first `N` rows as pointers, each checked to hold at least `w` sums. A plain loop
    /// over the constant `N`: `std::array::from_fn` of the sliced rows was an out-of-line
    /// call here, about 125 instructions per array and row (0.6 per pixel of the demosaic).
    #[inline(always)]
    fn row_ptrs<const N: usize>(rows: &[&[f32]], w: usize) -> [*const f32; N] {
        assert!(rows.len() >= N);
        let mut p = [std::ptr::null(); N];
        for (p, row) in p.iter_mut().zip(rows) {
            assert!(row.len() >= w);
            *p = row.as_ptr();
        }
        p
    }

    /// The window sum of 8 lanes at `x`: the first row times its weight, then one FMA per
    /// row (exact: whole numbers below 2^24).
    #[inline(always)]
    unsafe fn window_sum<const N: usize>(
        rows: &[*const f32; N],
        k: &[__m256; N],
        x: usize,
    ) -> __m256 {
        let mut acc = _mm256_setzero_ps();
        for (i, (&row, &k)) in rows.iter().zip(k).enumerate() {
            let v = _mm256_loadu_ps(row.add(x));
            acc = if i == 0 {
                _mm256_mul_ps(v, k)
            } else {
                _mm256_fmadd_ps(v, k, acc)
            };
        }
        acc
    }

    /// 16 lanes of i32 in `0..=65535` (two registers) packed to u16, in order.
    #[inline(always)]
    unsafe fn pack_u16(lo: __m256i, hi: __m256i) -> __m256i {
        // The unsigned-saturating pack is exact on these values; it interleaves 128-bit
        // lanes, which the permute puts back in order.
        _mm256_permute4x64_epi64::<0b11_01_10_00>(_mm256_packus_epi32(lo, hi))
    }

    /// [`super::vfinish_body`] for rows of at least L pixels, in blocks of L, the last one
    /// overlapping its neighbour. The normalisation leaves out the cap at 65535, which never
    /// changes a result (see [`normalise_whole`](super::normalise_whole)).
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA, and `out` at least L pixels; the other slices are
    /// checked to hold at least `out.len()`.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn vfinish_blocks<const KEEP: bool, const N: usize>(
        rows: &[&[f32]],
        weights: &[f32],
        recip: &[f32],
        mask: &[u16],
        own: &[u16],
        out: &mut [u16],
    ) {
        let w = out.len();
        assert!(w >= L && recip.len() >= w && mask.len() >= w && own.len() >= w);
        let rows: [*const f32; N] = row_ptrs(rows, w);
        let k: [__m256; N] = std::array::from_fn(|i| _mm256_set1_ps(weights[i]));
        let half = _mm256_set1_ps(0.5);
        // `normalise_sum_i32` on 8 lanes at x.
        let lanes = |x: usize| {
            let rc = _mm256_loadu_ps(recip.as_ptr().add(x));
            let q = _mm256_add_ps(_mm256_mul_ps(window_sum(&rows, &k, x), rc), half);
            _mm256_cvttps_epi32(q)
        };
        let op = out.as_mut_ptr();
        let block = |x: usize| {
            let q = pack_u16(lanes(x), lanes(x + L / 2));
            let q = if KEEP {
                // The class's own samples where `mask` is set (0xFFFF or 0: a byte blend).
                let load = |s: &[u16]| _mm256_loadu_si256(s.as_ptr().add(x) as *const __m256i);
                _mm256_blendv_epi8(q, load(own), load(mask))
            } else {
                q
            };
            _mm256_storeu_si256(op.add(x) as *mut __m256i, q);
        };
        // Whole blocks before the last, then the last one ending at the end (overlapping the
        // one before unless the length is a multiple of L). The bound as `x < last`, not
        // `x + L <= len`: LLVM then keeps one counter, two instructions fewer per block.
        let last = w - L;
        let mut x = 0;
        while x < last {
            block(x);
            x += L;
        }
        block(last);
    }

    /// [`super::restore_body`] for rows of at least L pixels, in blocks of L (the last one
    /// overlapping its neighbour, rewriting a few outputs with the same values).
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA, and `out` at least L pixels. The other slices may have
    /// any lengths of at least `out.len()` (checked): every load and store stays below it.
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub unsafe fn restore_blocks<const N: usize>(
        rows_a: &[&[f32]],
        rows_b: &[&[f32]],
        weights: &[f32],
        recip: &[f32],
        p: &[u16],
        floor: u16,
        max: u16,
        out: &mut [u16],
    ) {
        let w = out.len();
        assert!(w >= L && recip.len() >= w && p.len() >= w);
        let ra: [*const f32; N] = row_ptrs(rows_a, w);
        let rb: [*const f32; N] = row_ptrs(rows_b, w);
        let k: [__m256; N] = std::array::from_fn(|i| _mm256_set1_ps(weights[i]));
        let half = _mm256_set1_ps(0.5);
        let maxf = _mm256_set1_ps(max as f32);
        let floorf = _mm256_set1_ps(floor.max(1) as f32);
        // `normalise_whole`: multiply, add (two roundings, never fused), truncate.
        let whole = |num: __m256, rc: __m256| {
            let q = _mm256_add_ps(_mm256_mul_ps(num, rc), half);
            _mm256_round_ps::<{ _MM_FROUND_TO_ZERO | _MM_FROUND_NO_EXC }>(q)
        };
        // `ratio_whole` on 8 lanes at x, as i32.
        let lanes = |x: usize| {
            let rc = _mm256_loadu_ps(recip.as_ptr().add(x));
            let cl = whole(window_sum(&ra, &k, x), rc);
            let pcl = whole(window_sum(&rb, &k, x), rc);
            let ph = _mm_loadu_si128(p.as_ptr().add(x) as *const __m128i);
            let ph = _mm256_cvtepi32_ps(_mm256_cvtepu16_epi32(ph));
            // The reference divides by `max(pcl, 1)`; `pcl` is a whole number, so that is
            // `pcl` itself except at `pcl == 0`, which is below the floor (at least 1): there
            // the blend below keeps `cl`, whatever the divide by zero gave (inf or NaN, and
            // `min_ps(NaN, maxf)` is `maxf`, a finite lane). `min_ps(a, b)` is `a < b ? a : b`:
            // the reference's plain compare.
            let v = _mm256_add_ps(_mm256_div_ps(_mm256_mul_ps(ph, cl), pcl), half);
            let v = _mm256_min_ps(v, maxf);
            let dark = _mm256_cmp_ps::<_CMP_LT_OQ>(pcl, floorf);
            _mm256_cvttps_epi32(_mm256_blendv_ps(v, cl, dark))
        };
        let op = out.as_mut_ptr();
        let block = |x: usize| {
            let q = pack_u16(lanes(x), lanes(x + L / 2));
            _mm256_storeu_si256(op.add(x) as *mut __m256i, q);
        };
        // Whole blocks before the last, then the last one ending at the end (overlapping the
        // one before unless the length is a multiple of L). The bound as `x < last`, not
        // `x + L <= len`: LLVM then keeps one counter, two instructions fewer per block.
        let last = w - L;
        let mut x = 0;
        while x < last {
            block(x);
            x += L;
        }
        block(last);
    }
}

/// Steps 2 (for colour `c`), 4 and 5 in one pass per row: `C_low` from the black-subtracted
/// mosaic `raw` and `P_c,low` from `p_high` over the same sites and weights, then
/// `C_high = P_high / P_c,low * C_low`, written once into `out` (the rows `rows`). The same
/// numbers as running the three steps apart (the per-pixel reference), without the round trip
/// of `C_low` through memory. Not usable with the median, which must see all of `C_low` first.
#[allow(clippy::too_many_arguments)]
pub fn restore_rows(
    isa: Isa,
    layout: &Layout,
    table: &ClassRows,
    c: Channel,
    raw: Rows,
    p_high: Rows,
    rows: Range<usize>,
    floor: u16,
    max: u16,
    out: &mut [u16],
    scratch: &mut InterpScratch,
) {
    let tile = &layout.tile;
    let tent = layout.tents[c.index()];
    let pixel = |x: usize, y: usize| {
        let cl = normconv_pixel(&raw, tile, c, tent, x, y);
        let pcl = normconv_pixel(&p_high, tile, c, tent, x, y);
        ratio_pixel(p_high.row(y)[x], pcl, cl, floor, max)
    };
    let finish = |win: &Window, key: usize, y: usize, orow: &mut [u16]| {
        let n = win.live;
        let (ra, rb, k) = (&win.rows[0][..n], &win.rows[1][..n], &win.weights[..n]);
        let (recip, p) = (table.recip(c, key), p_high.row(y));
        restore_row(isa, ra, rb, k, recip, p, floor, max, orow);
    };
    let sources = [Some(&raw), Some(&p_high)];
    drive_rows(
        isa, table, c, tent, sources, max, rows, out, scratch, &pixel, &finish,
    );
}
