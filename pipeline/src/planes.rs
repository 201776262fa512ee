//! Owned image planes: one channel per [`Plane`], four channels (R, G, B, P or L, M, S, R) per
//! [`Rgbp`]. Callers make them once and hand them to the per-frame calls to fill.

use crate::cfa::Channel;

/// One channel, tightly packed (stride = width), row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Plane<T> {
    width: usize,
    height: usize,
    data: Vec<T>,
}

impl<T: Copy + Default> Plane<T> {
    /// A plane of `width x height` default values (zeros).
    pub fn new(width: usize, height: usize) -> Self {
        Plane {
            width,
            height,
            data: vec![T::default(); width * height],
        }
    }
}

impl<T> Plane<T> {
    /// Wraps existing data; `None` if its length is not `width * height`.
    pub fn from_vec(width: usize, height: usize, data: Vec<T>) -> Option<Self> {
        (data.len() == width * height).then_some(Plane {
            width,
            height,
            data,
        })
    }
    pub fn width(&self) -> usize {
        self.width
    }
    pub fn height(&self) -> usize {
        self.height
    }
    /// All samples, row-major.
    pub fn data(&self) -> &[T] {
        &self.data
    }
    /// All samples, row-major, writable.
    pub fn data_mut(&mut self) -> &mut [T] {
        &mut self.data
    }
    /// Row `y`.
    #[inline]
    pub fn row(&self, y: usize) -> &[T] {
        &self.data[y * self.width..(y + 1) * self.width]
    }
    /// Row `y`, writable.
    #[inline]
    pub fn row_mut(&mut self, y: usize) -> &mut [T] {
        &mut self.data[y * self.width..(y + 1) * self.width]
    }
}

/// Four planes of one size, indexed by [`Channel`] (R, G, B, P), in that order.
#[derive(Debug, Clone, PartialEq)]
pub struct Rgbp<T> {
    pub planes: [Plane<T>; 4],
}

impl<T: Copy + Default> Rgbp<T> {
    /// Four zeroed planes of `width x height`.
    pub fn new(width: usize, height: usize) -> Self {
        Rgbp {
            planes: std::array::from_fn(|_| Plane::new(width, height)),
        }
    }
}

impl<T> Rgbp<T> {
    pub fn width(&self) -> usize {
        self.planes[0].width()
    }
    pub fn height(&self) -> usize {
        self.planes[0].height()
    }
    /// The plane of channel `c`.
    pub fn plane(&self, c: Channel) -> &Plane<T> {
        &self.planes[c.index()]
    }
    /// The plane of channel `c`, writable.
    pub fn plane_mut(&mut self, c: Channel) -> &mut Plane<T> {
        &mut self.planes[c.index()]
    }
}
