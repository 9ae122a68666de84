//! The hot path's allocator: what a stage thread allocates while it processes a frame comes,
//! in constant time, from a pool the thread reserved and faulted in at start-up, not from the
//! system allocator, whose calls may take its arena lock, enter the kernel (brk, mmap,
//! munmap) and fault fresh pages in.
//!
//! The libraries on the hot path allocate inside their calls (tract a tensor per plan node
//! and run, iceoryx2 one `Rc` per loan; docs/performance.md) and offer no way to hand them
//! buffers; a pool under the global allocator serves them without changing them, as
//! real-time systems do with a TLSF heap (ROS 2's `tlsf_cpp`, RTOS heaps).
//!
//! How it works:
//! 1. A binary installs [`PoolAllocator`] as its global allocator and calls
//!    [`mark_installed`] (the `dynamo` binary does). Without it nothing below is used.
//! 2. A stage thread reserves its pool when it starts ([`ThreadPool::reserve`]): an anonymous
//!    mapping of the configured size, its pages faulted in, registered in one of
//!    [`MAX_POOLS`] slots and handed to TLSF (the `rlsf` crate: allocate and free in constant
//!    time, bounded fragmentation).
//! 3. Around each frame the runtime arms the pool ([`arm`], [`disarm`]): an allocation the
//!    thread makes while armed comes from its pool; one the pool cannot serve goes to the
//!    system allocator and is counted as such, so a pool too small shows in `allocs/f`.
//! 4. A block goes back to its pool by address, whoever frees it: the owning thread frees it
//!    into TLSF directly; another thread pushes it onto the pool's lock-free list of remote
//!    frees (written into the block itself), which the owner takes back on its next pooled
//!    allocation.
//! 5. At stop the thread releases its pool: unmapped when no block is outstanding, otherwise
//!    kept mapped for good (its blocks stay valid wherever they went; counted in
//!    [`orphaned_pools`]).
//!
//! Counting: [`thread_system_allocations`] and [`thread_pooled_allocations`] per thread, a
//! thread-local increment each (no lock, no syscall).

use rlsf::Tlsf;
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::{Cell, UnsafeCell};
use std::ptr::{null_mut, NonNull};
use std::sync::atomic::{AtomicBool, AtomicPtr, AtomicUsize, Ordering};

/// Pools that may exist at once in a process (a stage thread holds one).
pub const MAX_POOLS: usize = 64;

/// TLSF over one pool: blocks up to 512 MiB (32 << 24), 16 second-level classes.
type PoolTlsf = Tlsf<'static, u32, u16, 24, 16>;

/// A freed block on its way back to a pool owned by another thread, written into the block's
/// payload (TLSF's smallest payload is 16 bytes, 16-aligned).
struct RemoteFree {
    next: *mut RemoteFree,
    align: usize,
}

/// One registered pool.
struct Slot {
    /// Held by a thread's pool, or by an orphaned pool's mapping for good.
    taken: AtomicBool,
    /// Address range of the mapping, `[start, end)`; 0 when unregistered.
    start: AtomicUsize,
    end: AtomicUsize,
    /// Blocks handed out and not yet back in TLSF (owner only).
    outstanding: AtomicUsize,
    /// Blocks freed by other threads, a Treiber stack the owner empties with one swap.
    remote: AtomicPtr<RemoteFree>,
    /// The TLSF state: touched only by the owning thread.
    tlsf: UnsafeCell<PoolTlsf>,
}

// SAFETY: `tlsf` is only accessed by the thread that owns the slot (the one whose
// `CURRENT_POOL` names it); every other field is atomic.
unsafe impl Sync for Slot {}

impl Slot {
    const fn new() -> Self {
        Self {
            taken: AtomicBool::new(false),
            start: AtomicUsize::new(0),
            end: AtomicUsize::new(0),
            outstanding: AtomicUsize::new(0),
            remote: AtomicPtr::new(null_mut()),
            tlsf: UnsafeCell::new(Tlsf::new()),
        }
    }

    fn contains(&self, addr: usize) -> bool {
        let start = self.start.load(Ordering::Acquire);
        start != 0 && addr >= start && addr < self.end.load(Ordering::Acquire)
    }

    /// Owner only: put every remotely freed block back into TLSF.
    ///
    /// # Safety
    /// The caller owns the slot.
    unsafe fn take_back_remote_frees(&self) {
        if self.remote.load(Ordering::Relaxed).is_null() {
            return;
        }
        let mut node = self.remote.swap(null_mut(), Ordering::Acquire);
        while let Some(n) = NonNull::new(node) {
            // SAFETY: the node was written by `push_remote` into a block of this pool; the
            // swap's Acquire pairs with the push's Release.
            let RemoteFree { next, align } = unsafe { n.as_ptr().read() };
            // SAFETY: owner-only TLSF; the block came from it with this alignment.
            unsafe { (*self.tlsf.get()).deallocate(n.cast(), align) };
            self.outstanding.fetch_sub(1, Ordering::Relaxed);
            node = next;
        }
    }

    /// Any thread: hand a block of this pool back to its owner.
    ///
    /// # Safety
    /// `ptr` is a live block of this pool allocated with `align`.
    unsafe fn push_remote(&self, ptr: *mut u8, align: usize) {
        let node = ptr.cast::<RemoteFree>();
        let mut head = self.remote.load(Ordering::Relaxed);
        loop {
            // SAFETY: the block is ours to reuse (being freed) and holds >= 16 bytes, 16-aligned.
            unsafe { node.write(RemoteFree { next: head, align }) };
            match self.remote.compare_exchange_weak(
                head,
                node,
                Ordering::Release,
                Ordering::Relaxed,
            ) {
                Ok(_) => return,
                Err(h) => head = h,
            }
        }
    }
}

static SLOTS: [Slot; MAX_POOLS] = [const { Slot::new() }; MAX_POOLS];
/// Slots below this index have been used at least once (frees only look that far).
static SLOTS_USED: AtomicUsize = AtomicUsize::new(0);
static INSTALLED: AtomicBool = AtomicBool::new(false);
static ORPHANED_POOLS: AtomicUsize = AtomicUsize::new(0);

thread_local! {
    /// The calling thread's pool: slot index + 1, 0 = none.
    static CURRENT_POOL: Cell<usize> = const { Cell::new(0) };
    /// Whether the thread's allocations come from its pool now.
    static ARMED: Cell<bool> = const { Cell::new(false) };
    static SYSTEM_ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
    static POOLED_ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
}

/// Say that [`PoolAllocator`] is this process' global allocator (pools are reserved only
/// then).
pub fn mark_installed() {
    INSTALLED.store(true, Ordering::Release);
}

/// Whether [`mark_installed`] was called.
pub fn is_installed() -> bool {
    INSTALLED.load(Ordering::Acquire)
}

/// Allocations the calling thread made through the system allocator.
pub fn thread_system_allocations() -> u64 {
    SYSTEM_ALLOCATIONS.try_with(Cell::get).unwrap_or(0)
}

/// Allocations the calling thread's pool served.
pub fn thread_pooled_allocations() -> u64 {
    POOLED_ALLOCATIONS.try_with(Cell::get).unwrap_or(0)
}

/// Pools released with blocks still outstanding (kept mapped for good).
pub fn orphaned_pools() -> usize {
    ORPHANED_POOLS.load(Ordering::Relaxed)
}

/// Serve the calling thread's allocations from its pool from now on (no effect without one).
#[inline]
pub fn arm() {
    let _ = ARMED.try_with(|a| a.set(true));
}

/// Back to the system allocator.
#[inline]
pub fn disarm() {
    let _ = ARMED.try_with(|a| a.set(false));
}

/// The calling thread's pool armed for a scope (one frame): disarmed when dropped, on every
/// way out of the scope.
#[derive(Debug)]
pub struct Armed(std::marker::PhantomData<*const ()>);

impl Armed {
    /// Arm until the guard drops.
    #[inline]
    pub fn begin() -> Self {
        arm();
        Self(std::marker::PhantomData)
    }
}

impl Drop for Armed {
    #[inline]
    fn drop(&mut self) {
        disarm();
    }
}

/// Why a pool could not be reserved.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ReserveError {
    /// [`PoolAllocator`] is not the global allocator: a pool would serve nothing.
    #[error("the pool allocator is not this binary's global allocator")]
    NotInstalled,
    /// The thread already holds a pool.
    #[error("this thread already holds a pool")]
    AlreadyHeld,
    /// Every slot is taken.
    #[error("all {MAX_POOLS} pool slots are in use")]
    NoSlot,
    /// The size is below one page or above TLSF's largest block.
    #[error("pool size {0} bytes is outside 4 KiB..=512 MiB")]
    Size(usize),
    /// mmap failed (the errno).
    #[error("mapping the pool failed (errno {0})")]
    Map(i32),
}

/// The calling thread's pool, released when dropped (on the same thread: not `Send`).
#[derive(Debug)]
pub struct ThreadPool {
    slot: usize,
    bytes: usize,
    _not_send: std::marker::PhantomData<*const ()>,
}

impl ThreadPool {
    /// Reserve `bytes` for the calling thread, every page faulted in now.
    pub fn reserve(bytes: usize) -> Result<Self, ReserveError> {
        if !is_installed() {
            return Err(ReserveError::NotInstalled);
        }
        if CURRENT_POOL.with(Cell::get) != 0 {
            return Err(ReserveError::AlreadyHeld);
        }
        let page = 4096;
        let bytes = bytes.div_ceil(page) * page;
        if !(page..=(512 << 20) - 64).contains(&bytes) {
            return Err(ReserveError::Size(bytes));
        }
        let slot = (0..MAX_POOLS)
            .find(|&i| {
                SLOTS[i]
                    .taken
                    .compare_exchange(false, true, Ordering::AcqRel, Ordering::Relaxed)
                    .is_ok()
            })
            .ok_or(ReserveError::NoSlot)?;
        // SAFETY: a fresh private anonymous mapping; no existing memory is touched.
        let base = unsafe {
            libc::mmap(
                null_mut(),
                bytes,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_PRIVATE | libc::MAP_ANONYMOUS,
                -1,
                0,
            )
        };
        if base == libc::MAP_FAILED {
            SLOTS[slot].taken.store(false, Ordering::Release);
            return Err(ReserveError::Map(crate::rt::last_errno()));
        }
        let start = base as usize;
        if crate::rt::populate_range(start, start + bytes, crate::rt::Access::Write).is_err() {
            // Before Linux 5.14: touch every page instead.
            for off in (0..bytes).step_by(page) {
                // SAFETY: inside the fresh mapping.
                unsafe { (base as *mut u8).add(off).write_volatile(0) };
            }
        }
        let s = &SLOTS[slot];
        // SAFETY: this thread took the slot; the mapping is ours for good.
        unsafe {
            let block = NonNull::slice_from_raw_parts(NonNull::new_unchecked(base.cast()), bytes);
            (*s.tlsf.get()).insert_free_block_ptr(block);
        }
        s.outstanding.store(0, Ordering::Relaxed);
        s.end.store(start + bytes, Ordering::Release);
        s.start.store(start, Ordering::Release);
        SLOTS_USED.fetch_max(slot + 1, Ordering::AcqRel);
        CURRENT_POOL.with(|c| c.set(slot + 1));
        Ok(Self {
            slot,
            bytes,
            _not_send: std::marker::PhantomData,
        })
    }

    /// The pool's size, bytes.
    pub fn bytes(&self) -> usize {
        self.bytes
    }
}

impl Drop for ThreadPool {
    fn drop(&mut self) {
        disarm();
        let _ = CURRENT_POOL.try_with(|c| c.set(0));
        let s = &SLOTS[self.slot];
        // SAFETY: this thread owned the slot until the line above; no other thread touches
        // its TLSF.
        unsafe { s.take_back_remote_frees() };
        if s.outstanding.load(Ordering::Relaxed) != 0 {
            ORPHANED_POOLS.fetch_add(1, Ordering::Relaxed);
            return;
        }
        let start = s.start.swap(0, Ordering::AcqRel);
        s.end.store(0, Ordering::Release);
        // SAFETY: no block of the mapping is outstanding, and it is unregistered.
        unsafe {
            libc::munmap(start as *mut libc::c_void, self.bytes);
            *s.tlsf.get() = Tlsf::new();
        }
        s.taken.store(false, Ordering::Release);
    }
}

/// The slot whose mapping holds `addr`.
#[inline]
fn pool_of(addr: usize) -> Option<usize> {
    (0..SLOTS_USED.load(Ordering::Acquire)).find(|&i| SLOTS[i].contains(addr))
}

/// The calling thread's armed pool, if any: slot index.
#[inline]
fn armed_pool() -> Option<usize> {
    if !ARMED.try_with(Cell::get).unwrap_or(false) {
        return None;
    }
    CURRENT_POOL.try_with(Cell::get).ok()?.checked_sub(1)
}

/// Whether the calling thread owns `slot`.
#[inline]
fn owns(slot: usize) -> bool {
    CURRENT_POOL.try_with(Cell::get).unwrap_or(0) == slot + 1
}

fn count(counter: &'static std::thread::LocalKey<Cell<u64>>) {
    let _ = counter.try_with(|c| c.set(c.get() + 1));
}

/// The global allocator: the system allocator, with each stage thread's armed pool in front.
pub struct PoolAllocator;

impl PoolAllocator {
    /// From the armed pool, or null.
    fn pooled(layout: Layout) -> *mut u8 {
        let Some(slot) = armed_pool() else {
            return null_mut();
        };
        let s = &SLOTS[slot];
        // SAFETY: the calling thread owns the slot (armed_pool reads its own CURRENT_POOL).
        let tlsf = unsafe {
            s.take_back_remote_frees();
            &mut *s.tlsf.get()
        };
        // Room for a RemoteFree record in every block.
        let Ok(padded) = Layout::from_size_align(layout.size().max(16), layout.align()) else {
            return null_mut();
        };
        match tlsf.allocate(padded) {
            Some(p) => {
                s.outstanding.fetch_add(1, Ordering::Relaxed);
                count(&POOLED_ALLOCATIONS);
                p.as_ptr()
            }
            None => null_mut(),
        }
    }
}

// SAFETY: every block is either the system allocator's (forwarded unchanged) or a TLSF block
// of a registered pool with the caller's layout (size padded to >= 16); a block goes back to
// the allocator that made it, found by address, and a pool's TLSF is only touched by its
// owner.
unsafe impl GlobalAlloc for PoolAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let p = Self::pooled(layout);
        if !p.is_null() {
            return p;
        }
        count(&SYSTEM_ALLOCATIONS);
        // SAFETY: the caller's contract.
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        let p = Self::pooled(layout);
        if !p.is_null() {
            // SAFETY: a fresh block of at least layout.size() bytes.
            unsafe { p.write_bytes(0, layout.size()) };
            return p;
        }
        count(&SYSTEM_ALLOCATIONS);
        // SAFETY: the caller's contract.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        match pool_of(ptr as usize) {
            None => {
                // SAFETY: not a pool block, so the system allocator's.
                unsafe { System.dealloc(ptr, layout) }
            }
            Some(slot) if owns(slot) => {
                let s = &SLOTS[slot];
                // SAFETY: owner-only TLSF; the block is its, with this alignment.
                unsafe { (*s.tlsf.get()).deallocate(NonNull::new_unchecked(ptr), layout.align()) };
                s.outstanding.fetch_sub(1, Ordering::Relaxed);
            }
            // SAFETY: a live block of that pool with this alignment.
            Some(slot) => unsafe { SLOTS[slot].push_remote(ptr, layout.align()) },
        }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if armed_pool().is_none() && pool_of(ptr as usize).is_none() {
            count(&SYSTEM_ALLOCATIONS);
            // SAFETY: a system block, the caller's contract.
            return unsafe { System.realloc(ptr, layout, new_size) };
        }
        // SAFETY: the caller guarantees new_size with layout.align() is a valid layout.
        let new_layout = unsafe { Layout::from_size_align_unchecked(new_size, layout.align()) };
        // SAFETY: non-zero size, as the caller guarantees.
        let new = unsafe { self.alloc(new_layout) };
        if !new.is_null() {
            // SAFETY: both blocks hold at least the smaller size; distinct blocks.
            unsafe {
                std::ptr::copy_nonoverlapping(ptr, new, layout.size().min(new_size));
                self.dealloc(ptr, layout);
            }
        }
        new
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// This crate's unit-test binary keeps the system allocator: a pool would serve nothing,
    /// so none is reserved (the pool itself is tested as a global allocator in
    /// `tests/pool_alloc.rs`).
    #[test]
    fn no_pool_without_the_allocator_installed() {
        assert!(!is_installed());
        assert_eq!(
            ThreadPool::reserve(1 << 20).unwrap_err(),
            ReserveError::NotInstalled
        );
    }
}
