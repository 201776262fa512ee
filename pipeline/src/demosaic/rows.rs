//! Row views of the demosaic's intermediate planes (the filtered mosaic, `P_high`): a plane of
//! `height` rows of which a thread holds only a contiguous span, kept in up to three pieces:
//! its halo above (rows of a neighbour's span that it computes again into a buffer of its own),
//! its own rows (its chunk of the shared plane) and its halo below. The kernels read their
//! sources through [`SampleRows`], so two threads can each write the rows they own while
//! reading their own copies of the rows around them.

use crate::planes::Plane;
use std::ops::Range;

/// A source of sample rows by their row number in the whole plane.
pub trait SampleRows {
    fn width(&self) -> usize;
    fn height(&self) -> usize;
    /// Row `y` (panics if this source does not hold it).
    fn row(&self, y: usize) -> &[u16];
}

impl SampleRows for Plane<u16> {
    #[inline]
    fn width(&self) -> usize {
        Plane::width(self)
    }
    #[inline]
    fn height(&self) -> usize {
        Plane::height(self)
    }
    #[inline]
    fn row(&self, y: usize) -> &[u16] {
        Plane::row(self, y)
    }
}

/// Read-only rows `above.start..below.end` of a `width x height` plane in three pieces.
#[derive(Clone, Copy)]
pub struct Rows<'a> {
    width: usize,
    height: usize,
    /// First row of each piece: above, own, below (each starts where the one before ends).
    starts: [usize; 3],
    /// Rows of the own piece (`starts[2] - starts[1]`).
    own_rows: usize,
    pieces: [&'a [u16]; 3],
}

impl<'a> Rows<'a> {
    /// All of `plane`.
    pub fn of(plane: &'a Plane<u16>) -> Self {
        let (w, h) = (plane.width(), plane.height());
        Rows {
            width: w,
            height: h,
            starts: [0, 0, h],
            own_rows: h,
            pieces: [&[], plane.data(), &[]],
        }
    }
}

impl SampleRows for Rows<'_> {
    #[inline]
    fn width(&self) -> usize {
        self.width
    }
    #[inline]
    fn height(&self) -> usize {
        self.height
    }
    #[inline]
    fn row(&self, y: usize) -> &[u16] {
        let w = self.width;
        // The own rows first, with one compare (most rows a kernel reads are its own).
        let own = y.wrapping_sub(self.starts[1]);
        if own < self.own_rows {
            return &self.pieces[1][own * w..(own + 1) * w];
        }
        let i = if y >= self.starts[2] { 2 } else { 0 };
        // Below `starts[0]` the subtraction wraps and the slice index panics.
        let at = y.wrapping_sub(self.starts[i]).wrapping_mul(w);
        &self.pieces[i][at..at + w]
    }
}

/// A thread's writable rows of one plane: `own` (its rows of the shared plane) and its halo
/// rows above and below in buffers of its own, `reach` rows each way (fewer at the image's
/// top and bottom).
pub struct RowsMut<'a> {
    width: usize,
    height: usize,
    starts: [usize; 3],
    end: usize,
    pieces: [&'a mut [u16]; 3],
}

impl<'a> RowsMut<'a> {
    /// The rows `own_rows` of a `width x height` plane in `own`, and the up to `reach` rows
    /// each side that are in the image in `above` and `below` (at least that long).
    pub fn new(
        width: usize,
        height: usize,
        own_rows: Range<usize>,
        reach: usize,
        above: &'a mut [u16],
        own: &'a mut [u16],
        below: &'a mut [u16],
    ) -> Self {
        let first = own_rows.start.saturating_sub(reach);
        let end = (own_rows.end + reach).min(height);
        let above_n = (own_rows.start - first) * width;
        let below_n = (end - own_rows.end) * width;
        RowsMut {
            width,
            height,
            starts: [first, own_rows.start, own_rows.end],
            end,
            pieces: [&mut above[..above_n], own, &mut below[..below_n]],
        }
    }

    /// The first row held (the top of the halo above).
    pub fn first(&self) -> usize {
        self.starts[0]
    }

    /// Calls `f(rows, out)` for the parts of `span` in each piece, in order, with `out` those
    /// rows' samples.
    pub fn fill(&mut self, span: Range<usize>, mut f: impl FnMut(Range<usize>, &mut [u16])) {
        let w = self.width;
        for i in 0..3 {
            let end = if i == 2 { self.end } else { self.starts[i + 1] };
            let (a, b) = (span.start.max(self.starts[i]), span.end.min(end));
            if a < b {
                let at = (a - self.starts[i]) * w;
                f(a..b, &mut self.pieces[i][at..(b - self.starts[i]) * w]);
            }
        }
    }

    /// The rows held, read-only.
    pub fn rows(&self) -> Rows<'_> {
        Rows {
            width: self.width,
            height: self.height,
            starts: self.starts,
            own_rows: self.starts[2] - self.starts[1],
            pieces: [&*self.pieces[0], &*self.pieces[1], &*self.pieces[2]],
        }
    }
}
