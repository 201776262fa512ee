//! The bounded queue between the capture thread and the consumer (the pipeline, or the clip
//! writer of `mesopic record`): a fixed set of frame slots, made once, that circulate between
//! a free list and a FIFO of captured frames. Nothing is allocated after [`FrameRing::new`]:
//! the slots move between two collections whose capacity is the number of slots.
//!
//! Two policies when the consumer falls behind:
//! - [`Overflow::DropOldest`] (live sources): the capture thread takes back the oldest queued
//!   frame, counts it dropped and fills it again, so the consumer always gets the newest frames
//!   and the latency from capture to display stays bounded by the queue length;
//! - [`Overflow::Wait`] (files read as fast as they go): the capture thread waits for a free
//!   slot, nothing is dropped.

use std::collections::VecDeque;
use std::sync::{Condvar, Mutex, MutexGuard};
use std::time::Instant;

use mesopic_platform::{FrameFormat, FrameInfo, FrameMeta, RawFrameBuf};

/// What the capture thread does when every slot is taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Overflow {
    /// Reuse the oldest queued frame (counted as dropped).
    DropOldest,
    /// Wait for the consumer to give a slot back.
    Wait,
}

/// One frame in flight: the samples, their metadata and when they were captured.
#[derive(Debug)]
pub struct Slot {
    pub buf: RawFrameBuf,
    pub info: FrameInfo,
    /// When the source handed the frame over (the start of the latency).
    pub captured: Instant,
}

#[derive(Debug)]
struct State {
    free: Vec<Slot>,
    queued: VecDeque<Slot>,
    /// The capture side has finished: no more frames will be queued.
    closed: bool,
    dropped: u64,
    /// Most frames that were queued at once.
    high_water: usize,
}

/// The queue. Shared by reference between the two threads (`std::thread::scope`).
#[derive(Debug)]
pub struct FrameRing {
    state: Mutex<State>,
    /// Signalled when a frame is queued, a slot is freed, or the ring is closed.
    changed: Condvar,
    overflow: Overflow,
    slots: usize,
}

impl FrameRing {
    /// `slots` buffers for frames of `format` (at least 2: one being captured, one being
    /// consumed; each further slot is one more frame of queue).
    pub fn new(format: FrameFormat, slots: usize, overflow: Overflow) -> FrameRing {
        let slots = slots.max(2);
        let empty = FrameInfo {
            meta: FrameMeta {
                sequence: 0,
                timestamp_ns: 0,
                exposure_s: 0.0,
                analogue_gain: 1.0,
            },
            bracket_index: 0,
            bracket_count: 1,
        };
        let now = Instant::now();
        let free = (0..slots)
            .map(|_| Slot {
                buf: RawFrameBuf::new(format),
                info: empty,
                captured: now,
            })
            .collect();
        FrameRing {
            state: Mutex::new(State {
                free,
                queued: VecDeque::with_capacity(slots),
                closed: false,
                dropped: 0,
                high_water: 0,
            }),
            changed: Condvar::new(),
            overflow,
            slots,
        }
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        // A panic in the other thread is reported by its join; the state itself stays valid.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Capture side: a slot to fill. With [`Overflow::DropOldest`] it never waits (it takes
    /// back the oldest queued frame if no slot is free); with [`Overflow::Wait`] it waits.
    /// `None` only if the ring was closed by the consumer ([`FrameRing::abort`]).
    pub fn acquire(&self) -> Option<Slot> {
        let mut s = self.lock();
        loop {
            if s.closed {
                return None;
            }
            if let Some(slot) = s.free.pop() {
                return Some(slot);
            }
            if self.overflow == Overflow::DropOldest {
                if let Some(slot) = s.queued.pop_front() {
                    s.dropped += 1;
                    return Some(slot);
                }
            }
            s = self.changed.wait(s).unwrap_or_else(|p| p.into_inner());
        }
    }

    /// Capture side: queues a filled slot for the consumer.
    pub fn push(&self, slot: Slot) {
        let mut s = self.lock();
        s.queued.push_back(slot);
        s.high_water = s.high_water.max(s.queued.len());
        drop(s);
        self.changed.notify_all();
    }

    /// Capture side: gives back a slot that was not filled (a skipped frame).
    pub fn give_back(&self, slot: Slot) {
        self.recycle(slot);
    }

    /// Capture side: no more frames. The consumer drains what is queued, then gets `None`.
    pub fn close(&self) {
        self.lock().closed = true;
        self.changed.notify_all();
    }

    /// Consumer side: stop the capture side too (on an error of the consumer).
    pub fn abort(&self) {
        let mut s = self.lock();
        let st = &mut *s;
        st.closed = true;
        while let Some(slot) = st.queued.pop_front() {
            st.free.push(slot);
        }
        drop(s);
        self.changed.notify_all();
    }

    /// Consumer side: the oldest queued frame, waiting for one; `None` once the ring is closed
    /// and empty.
    pub fn pop(&self) -> Option<Slot> {
        let mut s = self.lock();
        loop {
            if let Some(slot) = s.queued.pop_front() {
                return Some(slot);
            }
            if s.closed {
                return None;
            }
            s = self.changed.wait(s).unwrap_or_else(|p| p.into_inner());
        }
    }

    /// Consumer side: gives a consumed slot back to the capture side.
    pub fn recycle(&self, slot: Slot) {
        let mut s = self.lock();
        s.free.push(slot);
        drop(s);
        self.changed.notify_all();
    }

    /// Frames the capture side dropped because the consumer was behind.
    pub fn dropped(&self) -> u64 {
        self.lock().dropped
    }

    /// Frames queued now.
    #[cfg(test)]
    pub fn queued(&self) -> usize {
        self.lock().queued.len()
    }

    /// Most frames that were queued at once.
    pub fn high_water(&self) -> usize {
        self.lock().high_water
    }

    /// Slots in the ring.
    pub fn slots(&self) -> usize {
        self.slots
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mesopic_pipeline::CfaTile;

    fn format() -> FrameFormat {
        FrameFormat {
            width: 4,
            height: 4,
            bit_depth: 12,
            black_level: 0,
            white_level: 4095,
            cfa: CfaTile::default(),
        }
    }

    fn fill(ring: &FrameRing, seq: u64) {
        let mut s = ring.acquire().unwrap();
        s.info.meta.sequence = seq;
        ring.push(s);
    }

    #[test]
    fn a_full_ring_drops_the_oldest_frames_and_counts_them() {
        let ring = FrameRing::new(format(), 3, Overflow::DropOldest);
        // Nobody consumes: 10 frames into 3 slots keep the 3 newest, 7 dropped.
        for seq in 0..10 {
            fill(&ring, seq);
        }
        assert_eq!(ring.dropped(), 7);
        assert_eq!(ring.queued(), 3);
        ring.close();
        let got: Vec<u64> =
            std::iter::from_fn(|| ring.pop().map(|s| s.info.meta.sequence)).collect();
        assert_eq!(got, [7, 8, 9]);
    }

    #[test]
    fn a_waiting_ring_loses_nothing_across_threads() {
        let ring = FrameRing::new(format(), 2, Overflow::Wait);
        let mut got = Vec::new();
        std::thread::scope(|sc| {
            sc.spawn(|| {
                for seq in 0..200 {
                    fill(&ring, seq);
                }
                ring.close();
            });
            while let Some(s) = ring.pop() {
                got.push(s.info.meta.sequence);
                ring.recycle(s);
            }
        });
        assert_eq!(got, (0..200).collect::<Vec<_>>());
        assert_eq!(ring.dropped(), 0);
        assert!(ring.high_water() <= 2);
    }

    #[test]
    fn the_consumer_holding_a_slot_still_leaves_the_capture_one() {
        // 2 slots: the consumer holds one, the capture side always gets the other (dropping
        // the queued frame), so a slow consumer never blocks a live source.
        let ring = FrameRing::new(format(), 2, Overflow::DropOldest);
        fill(&ring, 0);
        let held = ring.pop().unwrap();
        for seq in 1..5 {
            fill(&ring, seq);
        }
        assert_eq!(ring.dropped(), 3);
        ring.recycle(held);
        assert_eq!(ring.pop().unwrap().info.meta.sequence, 4);
    }
}
