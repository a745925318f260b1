//! A counting global allocator, shared by the allocation tests and the agent benchmark: while
//! `COUNTING` is set, every `alloc` / `realloc` (on any thread) adds one to `ALLOCS`; while
//! [`count_this_thread`] is on, those of the calling thread do (the network threads of a Zenoh
//! session allocate freely; only the control thread must not).
#![allow(dead_code)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use std::cell::Cell;

thread_local! {
    static THIS_THREAD: Cell<bool> = const { Cell::new(false) };
}

/// Counts (or stops counting) the calling thread's allocations.
pub fn count_this_thread(on: bool) {
    THIS_THREAD.with(|t| t.set(on));
}

fn counted() -> bool {
    COUNTING.load(Ordering::Relaxed) || THIS_THREAD.try_with(|t| t.get()).unwrap_or(false)
}

pub struct Counting;
pub static COUNTING: AtomicBool = AtomicBool::new(false);
pub static ALLOCS: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        if counted() {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        if counted() {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;
