//! A global-allocator wrapper that keeps large freed blocks for reuse.
//!
//! A frame allocates the same large tensors every time (tract's per-op outputs, padded copies
//! and packed panels: tens of MB each at 640×480). The system allocators return blocks that
//! size to the OS on free (glibc and musl serve them with `mmap`/`munmap`), so every frame
//! pays page faults and kernel zeroing for all of them again: 15 % of a frame's cycles on the
//! development machine (`perf`, dv-tract/README.md). [`RetainLarge`] keeps freed blocks of at
//! least [`RetainLarge::MIN_BLOCK`] bytes, up to a byte budget, and hands a block back out
//! for a request of the same size class and alignment (the next frame's same tensor, or one a
//! little smaller). Large blocks are allocated rounded up to their class — a quarter-octave,
//! at most 19 % more address space, untouched (so not resident) beyond the request.
//!
//! Install it in a binary (a library cannot choose the allocator):
//! ```
//! use dv_tract::alloc::RetainLarge;
//! #[global_allocator]
//! static GLOBAL: RetainLarge<std::alloc::System> = RetainLarge::new(std::alloc::System, 256 << 20);
//! let v = vec![0u8; 4 << 20]; // a large block: retained when dropped, reused by the next one
//! drop(v);
//! assert!(vec![1u8; 4 << 20].iter().all(|&b| b == 1));
//! ```
#![allow(unsafe_code)] // a GlobalAlloc is unsafe by definition; every block is documented

use core::alloc::{GlobalAlloc, Layout};
use core::cell::UnsafeCell;
use core::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

/// Retained blocks at most (a linear scan: a frame makes a few hundred large requests).
const SLOTS: usize = 256;

#[derive(Clone, Copy)]
struct Block {
    ptr: *mut u8,
    size: usize,
    align: usize,
}

const EMPTY: Block = Block {
    ptr: core::ptr::null_mut(),
    size: 0,
    align: 0,
};

struct Cache {
    blocks: [Block; SLOTS],
    bytes: usize,
}

/// The size class of a large request: rounded up to `m·2^(e−2)` with `m ∈ {4, 5, 6, 7}`
/// (quarter octaves), so a block fits every request of its class.
fn class(size: usize) -> usize {
    let e = usize::BITS - 1 - size.leading_zeros(); // 2^e ≤ size < 2^(e+1), e ≥ 16 here
    let step = 1usize << (e - 2);
    size.div_ceil(step) * step
}

/// Wraps the allocator `A`, retaining freed blocks of at least [`RetainLarge::MIN_BLOCK`]
/// bytes (up to `budget` bytes in all) for requests of the same size and alignment.
pub struct RetainLarge<A> {
    inner: A,
    budget: AtomicUsize,
    huge: AtomicBool,
    lock: AtomicBool,
    cache: UnsafeCell<Cache>,
}

// SAFETY: `cache` is only touched while `lock` is held (see `with_cache`); the retained
// blocks are plain memory owned by no one else.
unsafe impl<A: Sync> Sync for RetainLarge<A> {}

impl<A> RetainLarge<A> {
    /// Smallest block retained (smaller ones go straight to `A`, which keeps them in its heap).
    pub const MIN_BLOCK: usize = 64 << 10;

    /// `inner`, retaining at most `budget` bytes of freed large blocks.
    pub const fn new(inner: A, budget: usize) -> Self {
        RetainLarge {
            inner,
            budget: AtomicUsize::new(budget),
            huge: AtomicBool::new(false),
            lock: AtomicBool::new(false),
            cache: UnsafeCell::new(Cache {
                blocks: [EMPTY; SLOTS],
                bytes: 0,
            }),
        }
    }

    /// Changes the budget of retained bytes (0: retain nothing from now on; blocks already
    /// retained stay until reused, [`RetainLarge::trim_to`] or [`RetainLarge::release`]).
    pub fn set_budget(&self, bytes: usize) {
        self.budget.store(bytes, Ordering::Relaxed);
    }

    /// The budget of retained bytes.
    pub fn budget(&self) -> usize {
        self.budget.load(Ordering::Relaxed)
    }

    /// Asks the kernel to back fresh blocks of at least [`HUGE_BLOCK`] bytes with
    /// transparent huge pages (Linux `madvise(MADV_HUGEPAGE)`, which kernels with THP in
    /// `madvise` or `always` mode honour; elsewhere a no-op): a frame's tensors come fresh
    /// from the OS every pass, and faulting them in 4 kB at a time cost ~70 k page faults and
    /// ~15 % of a 640×480 frame. Only the 2 MB pages wholly inside the bytes asked for are
    /// marked, so nothing past a request becomes resident. Meant for an `A` that maps such
    /// blocks on their own and unmaps them on free (glibc with
    /// [`map_large_blocks`]`(HUGE_BLOCK)` or lower, musl): in an allocator that keeps and
    /// reuses freed ranges (glibc's heap, mimalloc's segments) `khugepaged` may turn marked,
    /// freed ranges back into resident huge pages.
    pub fn set_huge_pages(&self, on: bool) {
        self.huge.store(on, Ordering::Relaxed);
    }

    /// Bytes retained now (free blocks waiting for reuse).
    pub fn retained(&self) -> usize {
        self.with_cache(|c| c.bytes)
    }

    fn with_cache<R>(&self, f: impl FnOnce(&mut Cache) -> R) -> R {
        while self
            .lock
            .compare_exchange_weak(false, true, Ordering::Acquire, Ordering::Relaxed)
            .is_err()
        {
            core::hint::spin_loop();
        }
        // SAFETY: the lock is held, so this is the only reference to the cache; `f` cannot
        // allocate through `self` (it only moves block records).
        let r = f(unsafe { &mut *self.cache.get() });
        self.lock.store(false, Ordering::Release);
        r
    }

    /// A retained block of `layout`'s class (a class-rounded `layout`), taken out of the cache.
    fn take(&self, layout: Layout) -> Option<*mut u8> {
        self.with_cache(|c| {
            let b = c
                .blocks
                .iter_mut()
                .find(|b| !b.ptr.is_null() && b.size == layout.size() && b.align == layout.align())?;
            c.bytes -= b.size;
            Some(core::mem::replace(b, EMPTY).ptr)
        })
    }

    /// Keeps a freed block (a class-rounded layout) if a slot and the budget allow; false: the
    /// caller frees it.
    fn keep(&self, ptr: *mut u8, layout: Layout) -> bool {
        self.with_cache(|c| {
            if c.bytes + layout.size() > self.budget.load(Ordering::Relaxed) {
                return false;
            }
            let Some(slot) = c.blocks.iter_mut().find(|b| b.ptr.is_null()) else {
                return false;
            };
            *slot = Block {
                ptr,
                size: layout.size(),
                align: layout.align(),
            };
            c.bytes += layout.size();
            true
        })
    }
}

// SAFETY: every block handed out comes from `inner` with the same layout it is later freed
// or reused with (reuse requires an exact size and alignment match), and a retained block is
// owned by the cache alone until it is handed out again.
unsafe impl<A: GlobalAlloc> GlobalAlloc for RetainLarge<A> {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let Some(large) = Self::rounded(layout) else {
            // SAFETY: forwarded with the caller's (non-zero-size) layout.
            return unsafe { self.inner.alloc(layout) };
        };
        match self.take(large) {
            Some(p) => p,
            // SAFETY: a valid layout, no smaller than the caller's.
            None => self.fresh(unsafe { self.inner.alloc(large) }, layout),
        }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        let Some(large) = Self::rounded(layout) else {
            // SAFETY: as in `alloc`.
            return unsafe { self.inner.alloc_zeroed(layout) };
        };
        let p = match self.take(large) {
            Some(p) => p,
            // Huge pages must be asked for before the first touch, and a huge-page-aligned
            // `alloc_zeroed` touches (std's System zeroes over-aligned blocks by hand): take
            // the block unzeroed, mark it, then zero it here.
            // SAFETY: as in `alloc`.
            None if self.huge_eligible(layout) => self.fresh(unsafe { self.inner.alloc(large) }, layout),
            // SAFETY: as in `alloc`; a fresh block from `inner` may come zeroed for free.
            None => return unsafe { self.inner.alloc_zeroed(large) },
        };
        if !p.is_null() {
            // SAFETY: `p` is a live block of at least `layout.size()` bytes, the caller's now.
            unsafe { core::ptr::write_bytes(p, 0, layout.size()) };
        }
        p
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        match Self::rounded(layout) {
            Some(large) if self.keep(ptr, large) => {}
            // SAFETY: `ptr` came from `inner` with this (rounded, if large) layout.
            Some(large) => unsafe { self.inner.dealloc(ptr, large) },
            // SAFETY: as above.
            None => unsafe { self.inner.dealloc(ptr, layout) },
        }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if layout.size() < Self::MIN_BLOCK && new_size < Self::MIN_BLOCK {
            // SAFETY: small to small: `inner`'s own realloc, same contract.
            return unsafe { self.inner.realloc(ptr, layout, new_size) };
        }
        // SAFETY: the caller guarantees `new_size` rounded to `layout.align()` is valid.
        let new_layout = unsafe { Layout::from_size_align_unchecked(new_size, layout.align()) };
        if let (Some(old), Some(new)) = (Self::rounded(layout), Self::rounded(new_layout)) {
            if old == new {
                return ptr; // same class: the block already fits
            }
        }
        // A new block (maybe retained), copy, free the old one here.
        // SAFETY: a valid non-zero layout (GlobalAlloc::realloc's contract).
        let new = unsafe { self.alloc(new_layout) };
        if !new.is_null() {
            // SAFETY: both blocks are live and distinct; the copy stays within both.
            unsafe {
                core::ptr::copy_nonoverlapping(ptr, new, layout.size().min(new_size));
                self.dealloc(ptr, layout);
            }
        }
        new
    }
}

impl<A> RetainLarge<A> {
    /// A fresh large block from `inner` for `layout` (the request, not the rounded one):
    /// asks for huge pages on it when [`RetainLarge::set_huge_pages`] is on.
    fn fresh(&self, ptr: *mut u8, layout: Layout) -> *mut u8 {
        if !ptr.is_null() && self.huge_eligible(layout) {
            advise_huge(ptr, layout.size());
        }
        ptr
    }

    /// Whether a fresh block for `layout` gets huge pages now.
    fn huge_eligible(&self, layout: Layout) -> bool {
        layout.size() >= HUGE_BLOCK && self.huge.load(Ordering::Relaxed)
    }

    /// The class-rounded layout of a large request; `None` for small ones. Requests of at
    /// least [`HUGE_BLOCK`] bytes are also aligned to a huge page (whatever
    /// [`RetainLarge::set_huge_pages`] says, so a block is freed with the layout it was
    /// allocated with): unaligned, a 3 MB block would hold a whole 2 MB page a third of the
    /// time. It costs address space only.
    fn rounded(layout: Layout) -> Option<Layout> {
        if layout.size() < Self::MIN_BLOCK {
            return None;
        }
        let align = match layout.size() >= HUGE_BLOCK {
            true => layout.align().max(HUGE_PAGE),
            false => layout.align(),
        };
        Layout::from_size_align(class(layout.size()), align).ok()
    }
}

/// Fresh blocks at least this large get huge pages under [`RetainLarge::set_huge_pages`]:
/// no smaller than the pipeline's lean-heap mmap threshold, so under glibc only blocks
/// mapped on their own are marked. A marked range inside a heap that is trimmed and reused
/// would let `khugepaged` collapse its freed, nearly empty 2 MB ranges back into resident
/// huge pages.
pub const HUGE_BLOCK: usize = 2 << 20;

/// The transparent huge page size of x86-64 and of aarch64 with 4 kB pages.
const HUGE_PAGE: usize = 2 << 20;

/// Marks the whole huge pages inside `ptr .. ptr + len` for transparent huge pages.
fn advise_huge(ptr: *mut u8, len: usize) {
    let start = (ptr as usize).next_multiple_of(HUGE_PAGE);
    let end = (ptr as usize).saturating_add(len) / HUGE_PAGE * HUGE_PAGE;
    if end <= start {
        return;
    }
    #[cfg(target_os = "linux")]
    {
        // SAFETY: `start .. end` lies inside a live block just allocated (so mapped);
        // MADV_HUGEPAGE changes how the kernel backs those pages, never their contents, and
        // a kernel without THP refuses it (an error, ignored: the pages stay small).
        unsafe { libc::madvise(start as *mut libc::c_void, end - start, libc::MADV_HUGEPAGE) };
    }
}

/// Returns the C heap's free pages to the OS (glibc: `malloc_trim(0)`, which also releases
/// whole free pages inside the heap, not only at its top); true if the C library has the call
/// and released something. A no-op returning false elsewhere (musl, other systems).
pub fn trim_heap() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: `malloc_trim` only walks glibc's own free lists; any thread may call it.
        unsafe { libc::malloc_trim(0) == 1 }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

/// Has the C heap serve blocks of at least `bytes` straight from the OS and return them on
/// free (glibc: `mallopt(M_MMAP_THRESHOLD)`, which also stops glibc raising that threshold
/// after each large free, the behaviour that parks freed volume-sized tensors in the heap).
/// Process-wide; true if the C library took it, false elsewhere (musl, other systems).
pub fn map_large_blocks(bytes: usize) -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        let Ok(bytes) = libc::c_int::try_from(bytes) else {
            return false;
        };
        // SAFETY: `mallopt` only sets a glibc tunable; any thread may call it.
        unsafe { libc::mallopt(libc::M_MMAP_THRESHOLD, bytes) == 1 }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        let _ = bytes;
        false
    }
}

/// The knobs of a [`RetainLarge`] that a [`MemoryPolicy`](crate::pipeline::MemoryPolicy)
/// turns, whatever allocator it wraps: the binary that owns the process's global allocator
/// hands the pipeline a reference to it.
pub trait Retainer: Sync {
    /// [`RetainLarge::set_budget`], then [`RetainLarge::trim_to`] the new budget.
    fn retain(&self, bytes: usize);
    /// [`RetainLarge::budget`].
    fn budget(&self) -> usize;
    /// [`RetainLarge::set_huge_pages`].
    fn huge_pages(&self, on: bool);
}

impl<A: GlobalAlloc + Sync> Retainer for RetainLarge<A> {
    fn retain(&self, bytes: usize) {
        self.set_budget(bytes);
        self.trim_to(bytes);
    }

    fn budget(&self) -> usize {
        RetainLarge::budget(self)
    }

    fn huge_pages(&self, on: bool) {
        self.set_huge_pages(on);
    }
}

impl<A: GlobalAlloc> RetainLarge<A> {
    /// Frees every retained block back to the inner allocator (e.g. after the last frame of
    /// a size, to return the memory to the OS).
    pub fn release(&self) {
        self.trim_to(0);
    }

    /// Frees retained blocks back to the inner allocator, largest first, until at most
    /// `bytes` stay retained (e.g. after lowering the budget for a larger frame, whose peak
    /// would otherwise stack on blocks kept for a smaller one).
    pub fn trim_to(&self, bytes: usize) {
        loop {
            let next = self.with_cache(|c| {
                if c.bytes <= bytes {
                    return None;
                }
                let b = c
                    .blocks
                    .iter_mut()
                    .filter(|b| !b.ptr.is_null())
                    .max_by_key(|b| b.size)?;
                c.bytes -= b.size;
                Some(core::mem::replace(b, EMPTY))
            });
            let Some(b) = next else { break };
            // SAFETY: a retained block, taken out of the cache: it came from `inner` with
            // this size and alignment and nobody else holds it.
            unsafe {
                self.inner
                    .dealloc(b.ptr, Layout::from_size_align_unchecked(b.size, b.align))
            };
        }
    }
}
