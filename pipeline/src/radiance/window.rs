//! The exposure window: the last N demosaiced exposures of a bracket, kept in planes made once
//! in [`ExposureWindow::new`], so the merge can run once per incoming exposure (a sliding
//! window: output at sensor rate).
//!
//! Slots are `Rgbp<u16>` planes preallocated for the full capacity; a fixed-capacity
//! `heapless::Deque` holds the slot indices, oldest first. [`ExposureWindow::push`] copies a
//! frame into the oldest slot (or a free one while filling); [`ExposureWindow::push_swap`]
//! swaps buffers with the caller instead, so nothing is copied at all. Neither allocates.

use crate::error::PipelineError;
use crate::frame::FrameMeta;
use crate::planes::Rgbp;

/// The most exposures a window can hold. Why 16: video brackets are 2-5 exposures, and the
/// paper's offline response recovery uses 12; 16 covers both with a small fixed index queue.
pub const MAX_EXPOSURES: usize = 16;

/// Two exposures whose `exposure_s * analogue_gain` differ by less than this fraction count as
/// the same exposure. Why 1e-6: far below any real bracket step (at least a few percent) and
/// far above f64 rounding of a product of two settings.
const SAME_EXPOSURE_REL: f64 = 1e-6;

/// The last `capacity` exposures of a bracket, with their metadata.
#[derive(Debug)]
pub struct ExposureWindow {
    width: usize,
    height: usize,
    slots: Vec<Rgbp<u16>>,
    metas: Vec<FrameMeta>,
    /// Per slot, a bound on every sample of its planes when the pusher knows one
    /// ([`ExposureWindow::push_swap_bounded`]: the pipeline's demosaic caps its output at
    /// `white - black`); the merge then skips its per-sample clamp to the response's `max_dn`.
    bounds: Vec<Option<u16>>,
    /// Slot indices, oldest first.
    order: heapless::Deque<u8, MAX_EXPOSURES>,
}

impl ExposureWindow {
    /// A window of `capacity` exposures of `width x height` (1 ..= [`MAX_EXPOSURES`]).
    pub fn new(width: usize, height: usize, capacity: usize) -> Result<Self, PipelineError> {
        if width == 0 || height == 0 {
            return Err(PipelineError::geometry(
                "window.size",
                format!("{width}x{height}: an exposure needs at least one row and column"),
            ));
        }
        if !(1..=MAX_EXPOSURES).contains(&capacity) {
            return Err(PipelineError::value(
                "window.capacity",
                format!("{capacity}; expected 1 to {MAX_EXPOSURES} exposures"),
            ));
        }
        let blank = FrameMeta {
            sequence: 0,
            timestamp_ns: 0,
            exposure_s: 1.0,
            analogue_gain: 1.0,
        };
        Ok(ExposureWindow {
            width,
            height,
            slots: (0..capacity).map(|_| Rgbp::new(width, height)).collect(),
            metas: vec![blank; capacity],
            bounds: vec![None; capacity],
            order: heapless::Deque::new(),
        })
    }

    /// Width of every exposure in the window.
    pub fn width(&self) -> usize {
        self.width
    }
    /// Height of every exposure in the window.
    pub fn height(&self) -> usize {
        self.height
    }
    /// How many exposures the window keeps.
    pub fn capacity(&self) -> usize {
        self.slots.len()
    }
    /// How many exposures it holds now (grows to `capacity` while filling, then stays).
    pub fn len(&self) -> usize {
        self.order.len()
    }
    /// True before the first push (or after [`ExposureWindow::clear`]).
    pub fn is_empty(&self) -> bool {
        self.order.is_empty()
    }
    /// True once `capacity` exposures have been pushed.
    pub fn is_full(&self) -> bool {
        self.order.len() == self.slots.len()
    }
    /// Forgets every exposure (e.g. when the bracket schedule changes); keeps the buffers.
    pub fn clear(&mut self) {
        self.order.clear();
    }

    /// Exposure `i`, oldest first (`i < len()`).
    pub fn get(&self, i: usize) -> Option<(&Rgbp<u16>, &FrameMeta)> {
        let s = *self.order.iter().nth(i)? as usize;
        Some((&self.slots[s], &self.metas[s]))
    }
    /// The exposure pushed last.
    pub fn newest(&self) -> Option<(&Rgbp<u16>, &FrameMeta)> {
        let s = *self.order.back()? as usize;
        Some((&self.slots[s], &self.metas[s]))
    }
    /// The exposures held, oldest first.
    pub fn iter(&self) -> impl Iterator<Item = (&Rgbp<u16>, &FrameMeta)> + '_ {
        self.order
            .iter()
            .map(move |&s| (&self.slots[s as usize], &self.metas[s as usize]))
    }

    /// Copies `frame` into the window as the newest exposure, dropping the oldest once full.
    ///
    /// Errors (the window is left unchanged): a frame of another size; an exposure or gain that
    /// is zero, negative or not finite; a sequence number already in the window (the same frame
    /// pushed twice); an `exposure_s * analogue_gain` equal to one that stays in the window (a
    /// bracket needs distinct exposures; call [`ExposureWindow::clear`] when the schedule
    /// changes).
    pub fn push(&mut self, frame: &Rgbp<u16>, meta: FrameMeta) -> Result<(), PipelineError> {
        let slot = self.admit(frame, &meta)?;
        for (dst, src) in self.slots[slot].planes.iter_mut().zip(&frame.planes) {
            dst.data_mut().copy_from_slice(src.data());
        }
        self.commit(slot, meta, None);
        Ok(())
    }

    /// Like [`ExposureWindow::push`], but swaps buffers instead of copying: afterwards `frame`
    /// holds the evicted exposure's planes (or a blank slot while filling), ready to be the
    /// next demosaic target.
    pub fn push_swap(
        &mut self,
        frame: &mut Rgbp<u16>,
        meta: FrameMeta,
    ) -> Result<(), PipelineError> {
        self.push_swap_with(frame, meta, None)
    }

    /// [`ExposureWindow::push_swap`] of a frame whose every sample is at most `bound` (the
    /// caller's promise: the pipeline's demosaic caps its output at `white - black`). A merge
    /// whose every exposure is bounded by the response's `max_dn` skips its per-sample clamp
    /// ([`ExposureWindow::samples_at_most`]).
    pub(crate) fn push_swap_bounded(
        &mut self,
        frame: &mut Rgbp<u16>,
        meta: FrameMeta,
        bound: u16,
    ) -> Result<(), PipelineError> {
        debug_assert!(frame
            .planes
            .iter()
            .all(|p| p.data().iter().all(|&v| v <= bound)));
        self.push_swap_with(frame, meta, Some(bound))
    }

    fn push_swap_with(
        &mut self,
        frame: &mut Rgbp<u16>,
        meta: FrameMeta,
        bound: Option<u16>,
    ) -> Result<(), PipelineError> {
        let slot = self.admit(frame, &meta)?;
        std::mem::swap(&mut self.slots[slot], frame);
        self.commit(slot, meta, bound);
        Ok(())
    }

    /// Whether every exposure held was pushed with a bound of at most `max`
    /// ([`ExposureWindow::push_swap_bounded`]).
    pub(crate) fn samples_at_most(&self, max: u16) -> bool {
        self.order
            .iter()
            .all(|&s| matches!(self.bounds[s as usize], Some(b) if b <= max))
    }

    /// Validates a frame and returns the slot it will go to, changing nothing.
    fn admit(&self, frame: &Rgbp<u16>, meta: &FrameMeta) -> Result<usize, PipelineError> {
        for (c, p) in frame.planes.iter().enumerate() {
            if p.width() != self.width || p.height() != self.height {
                return Err(PipelineError::geometry(
                    "exposure.size",
                    format!(
                        "plane {c} of frame {} is {}x{}, but the bracket's exposures are {}x{}",
                        meta.sequence,
                        p.width(),
                        p.height(),
                        self.width,
                        self.height
                    ),
                ));
            }
        }
        meta.validate()?;
        let full = self.is_full();
        // The slot to be overwritten leaves the window: only the others must differ.
        let staying = self.order.iter().skip(usize::from(full));
        let effective = meta.exposure_s * meta.analogue_gain;
        for &s in staying {
            let m = &self.metas[s as usize];
            if m.sequence == meta.sequence {
                return Err(PipelineError::value(
                    "exposure.sequence",
                    format!("frame {} is already in the exposure window", meta.sequence),
                ));
            }
            let other = m.exposure_s * m.analogue_gain;
            if (effective - other).abs() <= SAME_EXPOSURE_REL * effective.max(other) {
                return Err(PipelineError::value(
                    "exposure_s",
                    format!(
                        "frame {} has exposure x gain {effective:e} s, the same as frame {} in \
                         the window; a bracket needs distinct exposures",
                        meta.sequence, m.sequence
                    ),
                ));
            }
        }
        Ok(if full {
            self.order.front().map_or(0, |&s| s as usize)
        } else {
            // While filling, slots are taken in order 0, 1, ...: slot `len` is still free.
            self.order.len()
        })
    }

    fn commit(&mut self, slot: usize, meta: FrameMeta, bound: Option<u16>) {
        if self.is_full() {
            self.order.pop_front();
        }
        self.metas[slot] = meta;
        self.bounds[slot] = bound;
        // Cannot fail: `order` holds at most `capacity <= MAX_EXPOSURES` indices, and one was
        // just popped if it was full. `slot < MAX_EXPOSURES <= u8::MAX`.
        let _ = self.order.push_back(slot as u8);
    }
}
