//! What the demosaic kernels derive once from a [`CfaTile`]: per channel class the tent radius
//! of its interpolation kernel, the interior normalisation of each tile phase, and the nearest
//! same-colour neighbours that bound each sample in the impulse filter.

use crate::cfa::{CfaTile, Channel};
use crate::error::PipelineError;

/// Largest tent radius tried when a class's samples are sparse: a 4x4 tile with one sample of a
/// class needs radius 4; beyond 8 the tile is not a colour filter array worth demosaicing.
const MAX_RADIUS: usize = 8;

/// The reciprocal of a normalisation sum `den >= 1`, correctly rounded to f32.
pub fn recip_of(den: u32) -> f32 {
    debug_assert!(den > 0);
    1.0 / den as f32
}

/// `num / den` as u16 through the f32 reciprocal: `trunc(num * recip + 0.5)`, capped at 65535.
///
/// Exact and portable: `num` is below 2^24 for every tent the fast kernels run (reach <= 3:
/// at most 256 x 65535), so it converts to f32 exactly; an IEEE single multiply and add are
/// correctly rounded on every CPU and Rust never fuses them, so x86_64 and aarch64, scalar and
/// vector lanes give the same bits. On multiples `num = v * den` the relative error of the
/// reciprocal (2^-24) moves the product by at most 65535 x 2^-24 < 0.004, so flat fields come
/// back exactly. (A u1.31 fixed-point reciprocal gave the same results but vectorised about 3x
/// slower: x86 has no 32x32->64 lane multiply beyond the even-lane `pmuludq`.)
#[inline(always)]
pub fn normalise_f32(num: u32, recip: f32) -> u16 {
    normalise_i32(num, recip) as u16
}

/// [`normalise_f32`] before its narrowing to u16: the same value, in `0..=65535`, as i32. Row
/// kernels that go on computing with the quotient (the ratio restore) keep it in 32-bit lanes
/// instead of packing to u16 and widening again.
#[inline(always)]
pub fn normalise_i32(num: u32, recip: f32) -> i32 {
    // `num < 2^24`, so the signed conversion is exact and a single instruction per lane.
    normalise_sum_i32((num as i32) as f32, recip)
}

/// [`normalise_i32`] of a sum the row kernels keep in f32 (a whole number below 2^24, so
/// exact, and the same f32 the reference converts its u32 sum to).
#[inline(always)]
pub fn normalise_sum_i32(num: f32, recip: f32) -> i32 {
    let q = num * recip + 0.5;
    // A plain compare (not `f32::min`, whose NaN rule costs extra instructions; q is never NaN).
    let q = if q < 65535.0 { q } else { 65535.0 };
    // SAFETY: q is in [0.5, 65535] (num >= 0, recip > 0, capped), so the truncation to i32 is
    // defined; the unchecked form vectorises without saturation fix-ups.
    unsafe { q.to_int_unchecked::<i32>() }
}

/// [`normalise_sum_i32`] as the whole number it is, in an f32 (exact: at most 65535), for
/// kernels that go on computing in f32 (the ratio restore): one truncation in place of a
/// conversion to i32 and back, and no cap.
///
/// The cap at 65535 never changes the result: the samples summed into `num` are at most 65535,
/// so `num <= 65535 den`; the reciprocal is at most `(1 + 2^-24) / den`, so the rounded product
/// is at most `65535 + 0.008` and the rounded sum with 0.5 below 65535.51. Truncation gives at
/// most 65535 with or without the cap (tested over the top of the range for every
/// normalisation sum of the fast kernels in `whole_quotients_equal_the_i32_ones`).
#[inline(always)]
pub fn normalise_whole(num: f32, recip: f32) -> f32 {
    // q >= 0.5, so truncation is the floor: the same whole number `to_int_unchecked` gives.
    (num * recip + 0.5).trunc()
}

/// The tent kernel of one channel class: weight `radius - |d|` for `|d| < radius`, separable.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tent {
    pub radius: usize,
}

impl Tent {
    /// Integer weight at offset `d`.
    #[inline(always)]
    pub fn weight(&self, d: isize) -> u32 {
        (self.radius as isize - d.abs()).max(0) as u32
    }
    /// Offsets with a non-zero weight: `-(radius-1)..=radius-1`.
    pub fn reach(&self) -> isize {
        self.radius as isize - 1
    }
}

/// Per-class interpolation data and impulse-filter neighbourhoods for one tile.
#[derive(Debug, Clone)]
pub struct Layout {
    pub tile: CfaTile,
    /// Tent per channel, indexed by `Channel::index()`.
    pub tents: [Tent; 4],
    /// Interior normalisation sum per channel and tile phase `[c][py * n + px]`.
    pub den: [[u32; 16]; 4],
    /// For each tile phase `py * n + px`, the offsets of the nearest same-channel sites (at
    /// least four) that bound a sample in the impulse filter.
    pub neighbours: [heapless::Vec<(i8, i8), MAX_NEIGHBOURS>; 16],
}

impl Layout {
    /// Derives the layout of `tile`.
    pub fn new(tile: CfaTile) -> Result<Layout, PipelineError> {
        let n = tile.size();
        let mut tents = [Tent { radius: 1 }; 4];
        let mut den = [[0u32; 16]; 4];
        for c in Channel::ALL {
            // Start from the mean sample spacing, then grow until every phase sees a sample.
            let spacing = ((n * n) as f64 / tile.count(c) as f64).sqrt().ceil() as usize;
            let mut radius = spacing.max(2);
            loop {
                let tent = Tent { radius };
                let sums = interior_den(&tile, c, tent);
                if sums.iter().take(n * n).all(|&s| s > 0) {
                    tents[c.index()] = tent;
                    den[c.index()] = sums;
                    break;
                }
                radius += 1;
                if radius > MAX_RADIUS {
                    return Err(PipelineError::Cfa(format!(
                        "{tile}: channel {} is too sparse to interpolate",
                        c.letter()
                    )));
                }
            }
        }
        let neighbours = std::array::from_fn(|ph| {
            if ph < n * n {
                nearest_same(&tile, ph % n, ph / n)
            } else {
                heapless::Vec::new()
            }
        });
        Ok(Layout {
            tile,
            tents,
            den,
            neighbours,
        })
    }

    /// The tile's width and height.
    pub fn n(&self) -> usize {
        self.tile.size()
    }

    /// The largest reach of any tent (rows of context a band needs above and below).
    pub fn max_reach(&self) -> usize {
        self.tents
            .iter()
            .map(|t| t.reach() as usize)
            .max()
            .unwrap_or(0)
    }
}

/// The normalisation sum `sum w(dx) w(dy) [site is c]` of an interior pixel of each phase.
fn interior_den(tile: &CfaTile, c: Channel, tent: Tent) -> [u32; 16] {
    let n = tile.size();
    let r = tent.reach();
    let mut out = [0u32; 16];
    for py in 0..n {
        for px in 0..n {
            let mut s = 0;
            for dy in -r..=r {
                for dx in -r..=r {
                    // Offset by a multiple of the tile so the coordinates stay positive.
                    let x = (px as isize + dx + 4 * n as isize) as usize;
                    let y = (py as isize + dy + 4 * n as isize) as usize;
                    if tile.channel_at(x, y) == c {
                        s += tent.weight(dx) * tent.weight(dy);
                    }
                }
            }
            out[py * n + px] = s;
        }
    }
    out
}

/// Most neighbours one sample is bounded by: a ring of up to eight plus four axial sites.
pub const MAX_NEIGHBOURS: usize = 12;

/// Offsets of the nearest sites of the same channel as phase (px, py): all sites at the
/// smallest distances, taken ring by ring until there are at least four, plus the nearest
/// same-channel site in each axial direction (+x, -x, +y, -y). The axial ones matter: on the
/// sparse tile the nearest rings are diagonal only, and a one-pixel horizontal or vertical
/// line would otherwise have no neighbour on the line and be clamped away.
fn nearest_same(tile: &CfaTile, px: usize, py: usize) -> heapless::Vec<(i8, i8), MAX_NEIGHBOURS> {
    let n = tile.size() as isize;
    let c = tile.channel_at(px, py);
    let mut cands: heapless::Vec<(i32, i8, i8), 128> = heapless::Vec::new();
    let reach = 4isize;
    for dy in -reach..=reach {
        for dx in -reach..=reach {
            if dx == 0 && dy == 0 {
                continue;
            }
            let x = (px as isize + dx + 4 * n) as usize;
            let y = (py as isize + dy + 4 * n) as usize;
            if tile.channel_at(x, y) == c {
                let _ = cands.push(((dx * dx + dy * dy) as i32, dx as i8, dy as i8));
            }
        }
    }
    cands.sort_unstable();
    let mut out = heapless::Vec::new();
    let mut i = 0;
    while i < cands.len() && out.len() < 4 {
        let d = cands[i].0;
        // Take the whole ring at this distance so the neighbourhood stays symmetric.
        while i < cands.len() && cands[i].0 == d {
            if out.push((cands[i].1, cands[i].2)).is_err() {
                break;
            }
            i += 1;
        }
    }
    // A tile repeats every n pixels, so each axis meets the channel again within n steps.
    for (ax, ay) in [(1isize, 0isize), (-1, 0), (0, 1), (0, -1)] {
        if let Some(k) = (1..=n).find(|&k| {
            let x = (px as isize + ax * k + 4 * n) as usize;
            let y = (py as isize + ay * k + 4 * n) as usize;
            tile.channel_at(x, y) == c
        }) {
            let off = ((ax * k) as i8, (ay * k) as i8);
            if !out.contains(&off) {
                let _ = out.push(off);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn radii_and_sums_of_the_sparse_tile() {
        let l = Layout::new(CfaTile::default()).unwrap();
        // P is a checkerboard: the 3x3 tent; R and B (2 per tile) need radius 3.
        assert_eq!(l.tents[Channel::P.index()].radius, 2);
        assert_eq!(l.tents[Channel::G.index()].radius, 2);
        assert_eq!(l.tents[Channel::R.index()].radius, 3);
        assert_eq!(l.tents[Channel::B.index()].radius, 3);
        // At a non-P site the four edge neighbours are P: 4 x (2 x 1) = 8.
        assert_eq!(l.den[Channel::P.index()][1], 8);
        // At a P site: the centre (2x2) and four corners (1x1).
        assert_eq!(l.den[Channel::P.index()][0], 8);
    }

    #[test]
    fn normalise_divides_exactly_on_multiples() {
        for den in 1..=256u32 {
            let r = recip_of(den);
            for v in [0u32, 1, 7, 4095, 65535] {
                assert_eq!(normalise_f32(v * den, r), v as u16, "den {den} v {v}");
            }
        }
    }

    #[test]
    fn whole_quotients_equal_the_i32_ones() {
        // Every normalisation sum of the fast kernels (tents up to radius 4: at most 16 x 16),
        // at the bottom of the range and over the top, where the i32 form's cap could act.
        for den in 1..=256u32 {
            let r = recip_of(den);
            for num in (0..4 * den).chain(65530 * den..=65535 * den) {
                let want = normalise_i32(num, r) as f32;
                assert_eq!(normalise_whole(num as f32, r), want, "den {den} num {num}");
            }
        }
    }

    #[test]
    fn impulse_neighbours_are_same_channel_and_at_least_four() {
        for name in ["SCF1WGWR", "SCF1WBWG", "RGBP"] {
            let tile = CfaTile::parse(name).unwrap();
            let l = Layout::new(tile).unwrap();
            let n = tile.size();
            for ph in 0..n * n {
                let (px, py) = (ph % n, ph / n);
                assert!(l.neighbours[ph].len() >= 4, "{name} phase {ph}");
                for &(dx, dy) in &l.neighbours[ph] {
                    let x = (px as isize + dx as isize + 16) as usize;
                    let y = (py as isize + dy as isize + 16) as usize;
                    assert_eq!(tile.channel_at(x, y), tile.channel_at(px, py));
                }
            }
        }
        // P sites of the sparse tile: the four diagonals and the four axial P sites at 2.
        let l = Layout::new(CfaTile::default()).unwrap();
        let mut d: Vec<_> = l.neighbours[0].iter().copied().collect();
        d.sort();
        let want = vec![
            (-2, 0),
            (-1, -1),
            (-1, 1),
            (0, -2),
            (0, 2),
            (1, -1),
            (1, 1),
            (2, 0),
        ];
        assert_eq!(d, want);
        // Every phase has a neighbour on each axis (so 1 px lines are kept).
        for ph in 0..16 {
            for axis in [(1, 0), (-1, 0), (0, 1), (0, -1)] {
                let on_axis = l.neighbours[ph]
                    .iter()
                    .any(|&(dx, dy)| (dx.signum(), dy.signum()) == axis && (dx == 0 || dy == 0));
                assert!(on_axis, "phase {ph} lacks a neighbour along {axis:?}");
            }
        }
    }
}
