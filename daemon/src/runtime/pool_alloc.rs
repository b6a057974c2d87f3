//! A global allocator that keeps the loop thread off the system heap.
//!
//! reach's own loop code allocates nothing. iceoryx2 0.10's
//! `Publisher::loan_uninit` however boxes one small `Rc` per loaned sample,
//! so each tick's two publishes would call malloc, which may take the
//! allocator's arena lock. While a thread is inside the loop (see
//! [`LoopScope`]), this allocator serves small requests from a fixed static
//! pool of blocks claimed and released with atomic bit operations: no
//! system call, no lock, bounded time. Anything else, and any request the
//! pool cannot serve, goes to the system allocator and, inside the loop, is
//! counted, so a test can prove that the loop never touched the heap.

use core::alloc::{GlobalAlloc, Layout};
use core::cell::{Cell, UnsafeCell};
use core::sync::atomic::{AtomicU64, Ordering};
use std::alloc::System;

/// Size of one pool block, bytes.
pub const BLOCK: usize = 256;
/// Blocks in the pool (one 64-bit occupancy word).
pub const BLOCKS: usize = 64;

#[repr(C, align(64))]
struct Pool(UnsafeCell<[[u8; BLOCK]; BLOCKS]>);

// SAFETY: blocks are handed out exclusively through the atomic occupancy bitmap.
#[allow(unsafe_code)]
unsafe impl Sync for Pool {}

static POOL: Pool = Pool(UnsafeCell::new([[0; BLOCK]; BLOCKS]));
static OCCUPIED: AtomicU64 = AtomicU64::new(0);
static POOL_ALLOCATIONS: AtomicU64 = AtomicU64::new(0);
static HEAP_ALLOCATIONS_IN_LOOP: AtomicU64 = AtomicU64::new(0);

thread_local! {
    static IN_LOOP: Cell<bool> = const { Cell::new(false) };
}

/// Marks the current thread as inside the loop for the scope's lifetime.
#[derive(Debug)]
pub struct LoopScope(());

impl LoopScope {
    /// Enters the loop scope on this thread.
    #[must_use]
    pub fn enter() -> Self {
        IN_LOOP.with(|f| f.set(true));
        Self(())
    }
}

impl Drop for LoopScope {
    fn drop(&mut self) {
        IN_LOOP.with(|f| f.set(false));
    }
}

/// Allocations the pool served (in the loop).
#[must_use]
pub fn pool_allocations() -> u64 {
    POOL_ALLOCATIONS.load(Ordering::Relaxed)
}

/// Allocations that reached the system heap while a thread was in the loop.
#[must_use]
pub fn heap_allocations_in_loop() -> u64 {
    HEAP_ALLOCATIONS_IN_LOOP.load(Ordering::Relaxed)
}

fn pool_range() -> (usize, usize) {
    let start = POOL.0.get() as usize;
    (start, start + BLOCK * BLOCKS)
}

fn claim() -> Option<usize> {
    let mut current = OCCUPIED.load(Ordering::Relaxed);
    loop {
        let free = (!current).trailing_zeros() as usize;
        if free >= BLOCKS {
            return None;
        }
        let bit = 1u64 << free;
        match OCCUPIED.compare_exchange_weak(
            current,
            current | bit,
            Ordering::Acquire,
            Ordering::Relaxed,
        ) {
            Ok(_) => return Some(free),
            Err(now) => current = now,
        }
    }
}

/// The allocator; install it with `#[global_allocator]`.
#[derive(Debug)]
pub struct LoopAllocator;

// SAFETY: pool blocks are 64-byte aligned, BLOCK bytes long, and owned by
// exactly one allocation between claim and release; everything else is
// forwarded to the system allocator with the caller's contract.
#[allow(unsafe_code)]
unsafe impl GlobalAlloc for LoopAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        // `try_with`: during thread teardown the flag may be gone; use the heap.
        let in_loop = IN_LOOP.try_with(Cell::get).unwrap_or(false);
        if in_loop {
            if layout.size() <= BLOCK
                && layout.align() <= 64
                && let Some(i) = claim()
            {
                POOL_ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
                return unsafe { POOL.0.get().cast::<u8>().add(i * BLOCK) };
            }
            HEAP_ALLOCATIONS_IN_LOOP.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        let (start, end) = pool_range();
        let addr = ptr as usize;
        if (start..end).contains(&addr) {
            let i = (addr - start) / BLOCK;
            OCCUPIED.fetch_and(!(1u64 << i), Ordering::Release);
        } else {
            unsafe { System.dealloc(ptr, layout) }
        }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let (start, end) = pool_range();
        if (start..end).contains(&(ptr as usize)) {
            // Move out of the pool: allocate anew (pool or heap) and copy.
            let Ok(new_layout) = Layout::from_size_align(new_size, layout.align()) else {
                return core::ptr::null_mut();
            };
            let fresh = unsafe { self.alloc(new_layout) };
            if !fresh.is_null() {
                unsafe { core::ptr::copy_nonoverlapping(ptr, fresh, layout.size().min(new_size)) };
                unsafe { self.dealloc(ptr, layout) };
            }
            return fresh;
        }
        if IN_LOOP.try_with(Cell::get).unwrap_or(false) {
            HEAP_ALLOCATIONS_IN_LOOP.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}
