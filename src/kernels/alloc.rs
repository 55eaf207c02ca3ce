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
//! those passes (docs/performance-log.md, "Measurements moved out of the kernels' comments"). Nothing here
//! changes any computed value.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::Mutex;

/// Smallest block size that is cached (smaller ones go straight to the system allocator). 256 KiB, so that the
/// activations of ResNet-18's layer4 and the buffers of its small downsample convs (0.4–0.8 MB), which glibc
/// maps and unmaps on every call, are reused too
/// (docs/performance-log.md, "Measurements moved out of the kernels' comments").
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

/// A vector of `n` elements made chunk by chunk (no chunk when n = 0): chunk i (elements `i·chunk ..`, the last
/// one shorter) is set to `T::default()` and then handed to `fill(i, chunk)`, on the rayon pool when there is
/// more than one chunk.
///
/// `vec![0.0; n]` zeroes a block this allocator recycles with one `memset` on the calling thread, while the
/// pool's workers wait. Here each chunk is zeroed by the thread that fills it, while the chunk is in its cache. Which thread runs a chunk never changes a value.
pub fn par_filled<T: Copy + Default + Send>(
    n: usize,
    chunk: usize,
    fill: impl Fn(usize, &mut [T]) + Sync,
) -> Vec<T> {
    use rayon::prelude::*;
    use std::mem::MaybeUninit;
    let chunk = chunk.max(1);
    let mut v: Vec<T> = Vec::with_capacity(n);
    let run = |i: usize, c: &mut [MaybeUninit<T>]| {
        c.fill(MaybeUninit::new(T::default()));
        // SAFETY: every element of c was initialised on the line above, and MaybeUninit<T> has T's layout.
        let c = unsafe { &mut *(c as *mut [MaybeUninit<T>] as *mut [T]) };
        fill(i, c);
    };
    let spare = &mut v.spare_capacity_mut()[..n];
    if n == 0 {
        return v;
    } else if n <= chunk {
        run(0, spare);
    } else {
        spare
            .par_chunks_mut(chunk)
            .enumerate()
            .for_each(|(i, c)| run(i, c));
    }
    // SAFETY: the chunks cover the first n elements, and each was initialised by `run` (a panic in `fill`
    // unwinds before this line, dropping v with length 0).
    unsafe { v.set_len(n) };
    v
}

/// Elements per chunk of [`par_zeroed`] (256 KB of f32).
const ZEROED_CHUNK: usize = 1 << 16;

/// `n` zeros, written in parallel chunks ([`par_filled`]): for buffers that a kernel then overwrites or adds into.
pub fn par_zeroed<T: Copy + Default + Send>(n: usize) -> Vec<T> {
    par_filled(n, ZEROED_CHUNK, |_, _| {})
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

    /// Every chunk is handed over once, zeroed, with its index and length (the last one shorter), on one
    /// thread and on two; fills that write only part of a chunk leave the rest zero; n = 0 hands over nothing.
    #[test]
    fn par_filled_zeroes_and_fills_each_chunk_once() {
        for threads in [1, 2] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                // a dirty block of the largest case's size class, for the cache to hand back
                drop(vec![1.0f64; 100_003]);
                for (n, chunk) in [(0, 4), (1, 4), (7, 3), (12, 4), (100_003, 1000)] {
                    let v: Vec<f64> = par_filled(n, chunk, |i, c: &mut [f64]| {
                        assert!(c.iter().all(|&x| x == 0.0), "chunk {i} not zeroed");
                        assert_eq!(c.len(), chunk.min(n - i * chunk), "chunk {i} length");
                        // the chunk's first element only: the rest must stay zero
                        c[0] = (i * 1000 + c.len()) as f64;
                    });
                    let expect: Vec<f64> = (0..n)
                        .map(|j| {
                            let i = j / chunk;
                            if j % chunk == 0 {
                                (i * 1000 + chunk.min(n - i * chunk)) as f64
                            } else {
                                0.0
                            }
                        })
                        .collect();
                    assert_eq!(v, expect, "n = {n}, chunk = {chunk}, {threads} thread(s)");
                }
                assert_eq!(par_zeroed::<f32>(300_001), vec![0.0f32; 300_001]);
            });
        }
    }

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
