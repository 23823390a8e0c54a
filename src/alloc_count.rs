//! A counting global allocator: `poe-calib bench` reports allocations per solve with it, which is
//! how "nothing is allocated per sample inside an iteration" is measured rather than claimed.
//! The count is per thread, so concurrent work does not disturb a measurement.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

/// The system allocator, counting allocations per thread.
pub struct Counting;

thread_local! {
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
}

// SAFETY: forwards to the system allocator unchanged; the counter is a const-initialised
// thread-local Cell without a destructor, so touching it cannot allocate or re-enter.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let _ = ALLOCATIONS.try_with(|c| c.set(c.get() + 1));
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let _ = ALLOCATIONS.try_with(|c| c.set(c.get() + 1));
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

/// Allocations made so far by the calling thread.
pub fn allocations() -> u64 {
    ALLOCATIONS.try_with(|c| c.get()).unwrap_or(0)
}

/// Keeps glibc's `malloc` from returning the top of the heap to the kernel after every solve.
///
/// A solve allocates its work buffers (about 150 KiB for the Puma) and frees them at the end;
/// with glibc's default 128 KiB trim threshold that free can shrink the heap, and the next solve
/// page-faults the same memory back in (measured: ~30 faults and ~35 us per m = 20 solve,
/// depending only on where the allocator happens to place the buffers). A long-running daemon
/// reuses that memory constantly, so it keeps up to 64 MiB of free heap instead, and takes
/// buffers below 32 MiB from the heap rather than from fresh mmaps; that is
/// retained address space, not growth (the heap is still reused first-fit).
pub fn tune_malloc() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        unsafe extern "C" {
            fn mallopt(param: i32, value: i32) -> i32;
        }
        const M_TRIM_THRESHOLD: i32 = -1;
        const M_MMAP_THRESHOLD: i32 = -3;
        // SAFETY: mallopt only sets allocator parameters; called once, before any threads.
        unsafe {
            mallopt(M_TRIM_THRESHOLD, 64 << 20);
            // Setting one threshold turns off glibc's adaptive mmap threshold, so set this one
            // too: the daemon's per-batch buffers (~136 KiB for 500 samples) would otherwise be
            // fresh mmaps, page-faulted and zeroed on every batch.
            mallopt(M_MMAP_THRESHOLD, 32 << 20);
        }
    }
}
