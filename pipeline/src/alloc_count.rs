//! A counting global allocator, for the tests and benchmarks that prove the per-frame path
//! allocates nothing. A binary opts in with
//! `#[global_allocator] static A: CountingAllocator = CountingAllocator;`
//! and reads [`allocations`] (every thread: right for multi-threaded runs) or
//! [`thread_allocations`] (the calling thread only: right for serial runs, immune to the
//! test harness's own threads allocating meanwhile) before and after the frames it checks.
//!
//! Every allocation, zeroed allocation and reallocation counts; deallocation does not.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicU64, Ordering};

/// The system allocator with counters around it.
pub struct CountingAllocator;

static ALL_THREADS: AtomicU64 = AtomicU64::new(0);

thread_local! {
    // `const` initialisation and no destructor: reading it never allocates, so it is safe to
    // touch from inside the allocator.
    static THIS_THREAD: Cell<u64> = const { Cell::new(0) };
}

fn count() {
    ALL_THREADS.fetch_add(1, Ordering::Relaxed);
    // `try_with`: during thread teardown the slot may be gone; the global count still runs.
    let _ = THIS_THREAD.try_with(|c| c.set(c.get() + 1));
}

// SAFETY: every method forwards to `System` with the caller's arguments unchanged; the
// counters are atomics and a const thread-local, which never allocate.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count();
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        count();
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

/// Allocations so far on every thread (only meaningful where [`CountingAllocator`] is the
/// global allocator).
pub fn allocations() -> u64 {
    ALL_THREADS.load(Ordering::Relaxed)
}

/// Allocations so far on the calling thread.
pub fn thread_allocations() -> u64 {
    THIS_THREAD.with(|c| c.get())
}
