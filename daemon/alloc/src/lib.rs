//! A global allocator that keeps the loop thread off the system heap, and
//! counts every allocation that thread makes.
//!
//! reach's own loop code allocates nothing. iceoryx2 0.10's
//! `Publisher::loan_uninit` however boxes one small `Rc` per loaned sample
//! (`../shared/notes/iceoryx2-0.10-hot-path.md`), so each tick's two
//! publishes would call malloc, which may take the allocator's arena lock.
//!
//! The loop thread is identified by its pthread handle, registered once by
//! the loop driver (`control_loop::run`) when the loop starts: every
//! allocation that thread makes from then on, by reach or by a library, is
//! seen here, with no scope anyone has to remember to enter. Small requests
//! are served from a fixed static pool of blocks claimed and released with
//! atomic bit operations (no system call, no lock, bounded time) and counted
//! as pool allocations; anything the pool cannot serve goes to the system
//! allocator and is counted as a loop heap allocation. Both counts go into
//! every `ServoStatus`, so an operator can read them off a running daemon.

use core::alloc::{GlobalAlloc, Layout};
use core::cell::UnsafeCell;
use core::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::alloc::System;

/// A class of equal blocks: `WORDS` × 64 blocks of `SIZE` bytes, claimed
/// and released through an atomic occupancy bitmap.
#[repr(C, align(64))]
struct Class<const SIZE: usize, const BLOCKS: usize, const WORDS: usize> {
    blocks: UnsafeCell<[[u8; SIZE]; BLOCKS]>,
    occupied: [AtomicU64; WORDS],
}

// SAFETY: a block is handed out to exactly one allocation at a time, through
// the atomic occupancy bitmap; the bytes are never touched by the pool itself.
#[allow(unsafe_code)]
unsafe impl<const SIZE: usize, const BLOCKS: usize, const WORDS: usize> Sync
    for Class<SIZE, BLOCKS, WORDS>
{
}

impl<const SIZE: usize, const BLOCKS: usize, const WORDS: usize> Class<SIZE, BLOCKS, WORDS> {
    const fn new() -> Self {
        Self {
            blocks: UnsafeCell::new([[0; SIZE]; BLOCKS]),
            occupied: [const { AtomicU64::new(0) }; WORDS],
        }
    }

    fn start(&self) -> usize {
        self.blocks.get() as usize
    }

    fn contains(&self, addr: usize) -> bool {
        (self.start()..self.start() + SIZE * BLOCKS).contains(&addr)
    }

    /// A free block, or `None` when the class is full.
    fn claim(&self) -> Option<*mut u8> {
        for (w, word) in self.occupied.iter().enumerate() {
            let mut current = word.load(Ordering::Relaxed);
            while current != u64::MAX {
                let free = (!current).trailing_zeros() as usize;
                match word.compare_exchange_weak(
                    current,
                    current | (1u64 << free),
                    Ordering::Acquire,
                    Ordering::Relaxed,
                ) {
                    Ok(_) => {
                        let i = w * 64 + free;
                        // SAFETY: i < BLOCKS, so the offset stays inside the array.
                        #[allow(unsafe_code)]
                        return Some(unsafe { self.blocks.get().cast::<u8>().add(i * SIZE) });
                    }
                    Err(now) => current = now,
                }
            }
        }
        None
    }

    /// Returns the block holding `addr` (which [`Self::contains`]).
    fn release(&self, addr: usize) {
        let i = (addr - self.start()) / SIZE;
        self.occupied[i / 64].fetch_and(!(1u64 << (i % 64)), Ordering::Release);
    }
}

/// Small blocks: iceoryx2's per-loan `Rc` (~48 B), two live per tick.
static SMALL: Class<256, 128, 2> = Class::new();
/// Larger blocks: the connection bookkeeping iceoryx2 allocates when a peer
/// joins (up to a few hundred bytes), so a connecting process never sends the
/// loop thread to the heap either.
static LARGE: Class<4096, 64, 1> = Class::new();

/// Largest request the pool serves, bytes.
pub const MAX_POOLED: usize = 4096;

static POOL_ALLOCATIONS: AtomicU64 = AtomicU64::new(0);
static HEAP_ALLOCATIONS_IN_LOOP: AtomicU64 = AtomicU64::new(0);
/// `pthread_self()` of the loop thread; 0 until the loop starts.
static LOOP_THREAD: AtomicUsize = AtomicUsize::new(0);

fn current_thread() -> usize {
    // SAFETY: pthread_self has no preconditions and never fails.
    #[allow(unsafe_code)]
    let id = unsafe { libc::pthread_self() };
    id as usize
}

fn on_loop_thread() -> bool {
    let loop_thread = LOOP_THREAD.load(Ordering::Relaxed);
    loop_thread != 0 && loop_thread == current_thread()
}

/// Registers the calling thread as the loop thread: from now on every
/// allocation it makes is served by the pool or counted as a heap
/// allocation. Called by the loop driver when the loop starts; a later call
/// (a second loop in the same process, as in tests) moves the registration.
pub fn register_loop_thread() {
    LOOP_THREAD.store(current_thread(), Ordering::Relaxed);
}

/// Ends the registration (the loop has returned); allocations of the former
/// loop thread go to the heap uncounted again.
pub fn unregister_loop_thread() {
    let _ = LOOP_THREAD.compare_exchange(current_thread(), 0, Ordering::Relaxed, Ordering::Relaxed);
}

/// Allocations of the loop thread the pool served.
#[must_use]
pub fn pool_allocations() -> u64 {
    POOL_ALLOCATIONS.load(Ordering::Relaxed)
}

/// Allocations of the loop thread that reached the system heap.
#[must_use]
pub fn heap_allocations_in_loop() -> u64 {
    HEAP_ALLOCATIONS_IN_LOOP.load(Ordering::Relaxed)
}

/// A pool block for `layout`, if one is free.
fn pooled(layout: Layout) -> Option<*mut u8> {
    if layout.align() > 64 {
        return None;
    }
    if layout.size() <= 256 {
        SMALL.claim().or_else(|| LARGE.claim())
    } else if layout.size() <= MAX_POOLED {
        LARGE.claim()
    } else {
        None
    }
}

/// Whether `ptr` is a pool block; if so, releases it.
fn release_if_pooled(ptr: *mut u8) -> bool {
    let addr = ptr as usize;
    if SMALL.contains(addr) {
        SMALL.release(addr);
        true
    } else if LARGE.contains(addr) {
        LARGE.release(addr);
        true
    } else {
        false
    }
}

fn pooled_size(ptr: *mut u8) -> Option<usize> {
    let addr = ptr as usize;
    if SMALL.contains(addr) {
        Some(256)
    } else if LARGE.contains(addr) {
        Some(MAX_POOLED)
    } else {
        None
    }
}

/// The allocator; install it with `#[global_allocator]`.
#[derive(Debug)]
pub struct LoopAllocator;

// SAFETY: pool blocks are 64-byte aligned, as long as their class says, and
// owned by exactly one allocation between claim and release; everything else
// is forwarded to the system allocator with the caller's contract.
#[allow(unsafe_code)]
unsafe impl GlobalAlloc for LoopAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if on_loop_thread() {
            if let Some(block) = pooled(layout) {
                POOL_ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
                return block;
            }
            HEAP_ALLOCATIONS_IN_LOOP.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        if !release_if_pooled(ptr) {
            unsafe { System.dealloc(ptr, layout) }
        }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if let Some(capacity) = pooled_size(ptr) {
            if new_size <= capacity {
                return ptr;
            }
            // Move out of the block: allocate anew (pool or heap) and copy.
            let Ok(new_layout) = Layout::from_size_align(new_size, layout.align()) else {
                return core::ptr::null_mut();
            };
            let fresh = unsafe { self.alloc(new_layout) };
            if !fresh.is_null() {
                unsafe { core::ptr::copy_nonoverlapping(ptr, fresh, layout.size().min(new_size)) };
                release_if_pooled(ptr);
            }
            return fresh;
        }
        if on_loop_thread() {
            HEAP_ALLOCATIONS_IN_LOOP.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}
