//! The process's global allocator: the system allocator plus a small cache of large freed blocks.
//!
//! A training step or a render allocates and frees the same large activation and gradient buffers every
//! iteration. glibc serves blocks above its mmap threshold (at most 32 MB) with fresh `mmap`s, so each one
//! costs a page fault per 4 KiB page on first touch and a `munmap` on free — a fifth of the NeRF render bench
//! was page faults. Here blocks of at least [`MIN_CACHED`] bytes are rounded up to a size class (a multiple of
//! 1/16 of their power of two, so at most 1/8 larger), and freed ones are kept (up to [`MAX_CACHED_BYTES`] in all, [`SLOTS`] blocks) for the next request
//! of the same class, already mapped. On Linux, fresh blocks of at least 4 MiB are advised to use transparent
//! huge pages (`madvise(MADV_HUGEPAGE)`, which this kind of host honours only when asked): the packed GEMM
//! streams weight panels of up to 9.4 MB and activations of tens of MB, and 2 MiB pages cut the TLB misses of
//! those passes (ResNet-18's layer4 GEMM alone, one thread, best of 15 alternated: 69.5–73.5 vs 67.7–70.8
//! GFLOP/s in 3 of 4 pairs). Nothing here changes any computed value.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::Mutex;

/// Smallest block size that is cached (smaller ones go straight to the system allocator). 256 KiB: the
/// activations of ResNet-18's layer4 and the buffers of its small downsample convs (0.4–0.8 MB) were below the
/// earlier 1 MiB, and glibc mapped and unmapped them on every call; with them cached, the ResNet-18 piece took
/// 2.3 times fewer page faults. The paper-scale step's peak rose from 9.06 to 9.62 GB with it, and stayed
/// there with the cached blocks below 1 MiB capped at 64 MB, so the cache's blocks are not the rise
/// (docs/performance-log.md, Zen 5, the afternoon of 2026-12-21).
pub const MIN_CACHED: usize = 256 << 10;
/// Most bytes kept in the cache at once.
pub const MAX_CACHED_BYTES: usize = 1 << 30;
/// Most blocks kept in the cache at once (twice the 64 of a 1 MiB threshold, for the smaller blocks).
pub const SLOTS: usize = 128;

/// The size class of a large request: rounded up to a multiple of 1/16 of its power of two.
fn size_class(size: usize) -> usize {
    let step = (size.next_power_of_two() / 16).max(4096);
    size.div_ceil(step) * step
}

/// Freed blocks: (class size, alignment, address), address 0 = empty slot.
struct Cache {
    slots: [(usize, usize, usize); SLOTS],
    bytes: usize,
}

static CACHE: Mutex<Cache> = Mutex::new(Cache {
    slots: [(0, 0, 0); SLOTS],
    bytes: 0,
});

/// The system allocator with a cache of large freed blocks (see the module docs).
pub struct RecyclingAllocator;

impl RecyclingAllocator {
    /// A cached block of exactly this class and alignment, if any.
    fn take(class: usize, align: usize) -> Option<*mut u8> {
        let mut c = CACHE.lock().ok()?;
        let i = c
            .slots
            .iter()
            .position(|&(s, a, p)| p != 0 && s == class && a == align)?;
        let p = c.slots[i].2;
        c.slots[i] = (0, 0, 0);
        c.bytes -= class;
        Some(p as *mut u8)
    }

    /// Keeps a freed block if there is room; false when the caller must free it.
    fn keep(ptr: *mut u8, class: usize, align: usize) -> bool {
        let Ok(mut c) = CACHE.lock() else {
            return false;
        };
        if c.bytes + class > MAX_CACHED_BYTES {
            return false;
        }
        let Some(i) = c.slots.iter().position(|s| s.2 == 0) else {
            return false;
        };
        c.slots[i] = (class, align, ptr as usize);
        c.bytes += class;
        true
    }
}

/// Asks the kernel to back the 2 MiB-aligned part of a fresh block with transparent huge pages.
fn huge_pages(p: *mut u8, len: usize) -> *mut u8 {
    #[cfg(target_os = "linux")]
    if !p.is_null() && len >= HUGE_MIN {
        const HUGE: usize = 2 << 20;
        let start = (p as usize).next_multiple_of(HUGE);
        let end = (p as usize + len) / HUGE * HUGE;
        if end > start {
            // SAFETY: madvise only gives advice about pages inside our own mapping [p, p + len); it changes
            // no contents (MADV_HUGEPAGE), and its failure is harmless.
            unsafe { libc::madvise(start as *mut libc::c_void, end - start, libc::MADV_HUGEPAGE) };
        }
    }
    p
}

/// Blocks at least this large are advised to use transparent huge pages.
const HUGE_MIN: usize = 4 << 20;

// SAFETY: every block handed out is either fresh from `System` with the layout (class size, align) or a block
// that `System` allocated with exactly that layout and that was freed to us (so nobody else holds it); blocks
// are freed to `System` with the same (class, align) layout they were allocated with, because `size_class` is a
// pure function of the size that `dealloc` receives. The cache stores addresses under a mutex, so a block is
// handed to at most one caller. Small blocks go to `System` unchanged.
unsafe impl GlobalAlloc for RecyclingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if layout.size() < MIN_CACHED {
            // SAFETY: forwarded with the caller's (valid, non-zero-size) layout.
            return unsafe { System.alloc(layout) };
        }
        let class = size_class(layout.size());
        if let Some(p) = Self::take(class, layout.align()) {
            return p;
        }
        match Layout::from_size_align(class, layout.align()) {
            // SAFETY: a valid layout no smaller than the request.
            Ok(l) => huge_pages(unsafe { System.alloc(l) }, class),
            Err(_) => std::ptr::null_mut(),
        }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if layout.size() < MIN_CACHED {
            // SAFETY: as in `alloc`.
            return unsafe { System.alloc_zeroed(layout) };
        }
        let class = size_class(layout.size());
        if let Some(p) = Self::take(class, layout.align()) {
            // SAFETY: the block is ours and at least `layout.size()` bytes long.
            unsafe { std::ptr::write_bytes(p, 0, layout.size()) };
            return p;
        }
        match Layout::from_size_align(class, layout.align()) {
            // SAFETY: as in `alloc`.
            Ok(l) => huge_pages(unsafe { System.alloc_zeroed(l) }, class),
            Err(_) => std::ptr::null_mut(),
        }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        if layout.size() < MIN_CACHED {
            // SAFETY: allocated by `System` with this layout (small blocks are never rounded).
            return unsafe { System.dealloc(ptr, layout) };
        }
        let class = size_class(layout.size());
        if Self::keep(ptr, class, layout.align()) {
            return;
        }
        // SAFETY: allocated by `System` with layout (class, align), see `alloc`.
        unsafe {
            System.dealloc(
                ptr,
                Layout::from_size_align_unchecked(class, layout.align()),
            )
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn size_classes_round_up_by_at_most_an_eighth() {
        for size in [
            MIN_CACHED,
            MIN_CACHED + 1,
            33_554_432,
            33_554_433,
            100_000_007,
        ] {
            let c = size_class(size);
            assert!(c >= size && (c - size) * 8 <= size, "{size} -> {c}");
            assert_eq!(size_class(c), c, "a class is its own class");
        }
    }
}
