//! The loop nest of the packed GEMM (BLIS's, with A and B swapped because our C is row-major with the
//! positions along n): tasks over column blocks, k blocks of [`KC`], the B panel in L1 while A panels stream
//! past, and the epilogue in the last k block's store.

use super::kernel::{KC, Kernel, run_tile};
use super::microkernel::Tile;
use super::pack::{PackedA, Rhs, Shifted, View, check_shifted, check_view, pack_b};
use crate::kernels::tuning::NC;
use rayon::prelude::*;

/// What the store of the last k block applies: `relu(c + bias[row])`.
#[derive(Clone, Copy, Default)]
pub struct Epilogue<'a> {
    /// Per-row (per output channel) bias, length m.
    pub bias: Option<&'a [f32]>,
    /// Clamp at zero after the bias.
    pub relu: bool,
}

impl Epilogue<'_> {
    /// The epilogue on one element of row i, outside the microkernel (the same operations in the same order).
    pub(super) fn apply(&self, i: usize, x: f32) -> f32 {
        let x = x + self.bias.map_or(0.0, |b| b[i]);
        if self.relu { x.max(0.0) } else { x }
    }
}

/// A raw pointer to C shared by the tasks of one call; each task writes a disjoint rectangle of C.
#[derive(Clone, Copy)]
pub(super) struct SharedC(pub(super) *mut f32);
// SAFETY: the pointer is only dereferenced inside `gemm_packed`'s tasks, whose (row, column) rectangles of C
// are disjoint (a grid of row blocks x column chunks), and the borrow of C outlives the parallel loop.
unsafe impl Send for SharedC {}
unsafe impl Sync for SharedC {}

impl SharedC {
    /// The pointer `o` floats on (never dereferenced here).
    pub(super) fn at(self, o: usize) -> *mut f32 {
        self.0.wrapping_add(o)
    }
}

/// `C = alpha·A·B (+ C0 if acc)` with A (m x k) and B (k x n) strided, C (m x n) row-major with row stride
/// `ldc`, then `epi` on every element. `parallel` spreads blocks of C over the rayon pool.
#[allow(clippy::too_many_arguments)]
pub fn gemm_packed(
    kernel: Kernel,
    m: usize,
    n: usize,
    k: usize,
    alpha: f32,
    a: View,
    b: View,
    c: &mut [f32],
    ldc: usize,
    acc: bool,
    epi: Epilogue,
    parallel: bool,
) {
    if n < kernel.nr() && m > n && m > 0 {
        return gemm_narrow(kernel, m, n, k, alpha, a, b, c, ldc, acc, epi, parallel);
    }
    let pa = PackedA::new(kernel, m, k, alpha, a);
    gemm_prepacked(&pa, n, Rhs::View(b), c, ldc, acc, epi, parallel);
}

/// A product with fewer columns than a tile (e.g. 512 channels x 20 positions) computed as its transpose,
/// `Cᵀ = Bᵀ·Aᵀ`, so that the vector lanes run along m; then `C (+)= Cᵀᵀ` and the epilogue.
#[allow(clippy::too_many_arguments)]
fn gemm_narrow(
    kernel: Kernel,
    m: usize,
    n: usize,
    k: usize,
    alpha: f32,
    a: View,
    b: View,
    c: &mut [f32],
    ldc: usize,
    acc: bool,
    epi: Epilogue,
    parallel: bool,
) {
    assert!(c.len() >= (m - 1) * ldc + n, "gemm_packed: C too small");
    let (at, bt) = (a.transpose(), b.transpose());
    let mut t = vec![0.0f32; n * m];
    let pb = PackedA::new(kernel, n, k, alpha, bt);
    gemm_prepacked(
        &pb,
        m,
        Rhs::View(at),
        &mut t,
        m,
        false,
        Epilogue::default(),
        parallel,
    );
    for i in 0..m {
        for (j, v) in c[i * ldc..i * ldc + n].iter_mut().enumerate() {
            let x = t[j * m + i];
            *v = epi.apply(i, if acc { x + *v } else { x });
        }
    }
}

/// [`gemm_packed`] with A already packed, and B stored or generated.
#[allow(clippy::too_many_arguments)]
pub fn gemm_prepacked(
    pa: &PackedA,
    n: usize,
    b: Rhs,
    c: &mut [f32],
    ldc: usize,
    acc: bool,
    epi: Epilogue,
    parallel: bool,
) {
    let (m, k, kernel) = (pa.m, pa.k, pa.kernel);
    if m == 0 || n == 0 {
        return;
    }
    assert!(c.len() >= (m - 1) * ldc + n, "gemm_packed: C too small");
    assert!(ldc >= n, "gemm_packed: ldc < n");
    if let Rhs::View(v) = &b {
        check_view(v, k, n, "B");
    }
    if let Rhs::Shifted(s) = &b {
        check_shifted(s, k, n, kernel.nr());
    }
    if let Some(bias) = epi.bias {
        assert_eq!(bias.len(), m, "gemm_packed: bias length");
    }
    if k == 0 {
        // no product: C0 (or 0) through the epilogue
        for i in 0..m {
            let row = &mut c[i * ldc..i * ldc + n];
            if !acc {
                row.fill(0.0);
            }
            row.iter_mut().for_each(|v| *v = epi.apply(i, *v));
        }
        return;
    }
    // the grid of blocks: column chunks of at most NC, narrower when that gives every thread two; row blocks
    // only when even NR-wide chunks are too few (each row block packs its own copy of B)
    let threads = if parallel {
        rayon::current_num_threads()
    } else {
        1
    };
    let nr = kernel.nr();
    let nc = if threads == 1 {
        NC
    } else {
        n.div_ceil(2 * threads).next_multiple_of(nr).clamp(nr, NC)
    };
    // the column chunks split n's NR-wide panels as evenly as whole panels allow (400 columns in four: 96, 96,
    // 96, 112, not 112, 112, 112, 64), so that two threads get about the same work; the chunks' widths do not
    // change any sum, so neither do they change the bits. Their number is a multiple of the thread count
    // where there are panels enough (2400 columns in six chunks of 400, not five of 480: with five, one
    // thread did three and the other waited)
    let col_panels = n.div_ceil(nr);
    let nb = n.div_ceil(nc);
    let nb = if threads > 1 && nb > threads && !nb.is_multiple_of(threads) {
        nb.next_multiple_of(threads).min(col_panels)
    } else {
        nb
    };
    let chunk_cols = |tb: usize| {
        let (p0, p1) = (tb * col_panels / nb, (tb + 1) * col_panels / nb);
        (p0 * nr)..(p1 * nr).min(n)
    };
    let panels = m.div_ceil(kernel.mr());
    let row_splits = if threads == 1 {
        1
    } else {
        (2 * threads).div_ceil(nb).clamp(1, panels)
    };
    let mc = panels.div_ceil(row_splits) * kernel.mr();
    let mb = m.div_ceil(mc);
    let shared = SharedC(c.as_mut_ptr());
    let task = |t: usize| {
        let i0 = (t / nb) * mc;
        let block = Block {
            kernel,
            m,
            k,
            rows: i0..(i0 + mc).min(m),
            cols: chunk_cols(t % nb),
            pa: &pa.data,
            b: &b,
            ldc,
            acc,
            epi,
        };
        // SAFETY: task t writes only rows i0..i0+mc and its column chunk of C, which no other task touches
        // (see SharedC); C holds (m - 1)·ldc + n elements (asserted above).
        unsafe { block.run(shared) };
    };
    if threads > 1 && mb * nb > 1 {
        (0..mb * nb).into_par_iter().for_each(task);
    } else {
        (0..mb * nb).for_each(task);
    }
}

/// One block of C (rows x columns) computed by one task.
struct Block<'a> {
    pub(super) kernel: Kernel,
    pub(super) m: usize,
    pub(super) k: usize,
    pub(super) rows: std::ops::Range<usize>,
    pub(super) cols: std::ops::Range<usize>,
    pub(super) pa: &'a [f32],
    pub(super) b: &'a Rhs<'a>,
    pub(super) ldc: usize,
    pub(super) acc: bool,
    pub(super) epi: Epilogue<'a>,
}

thread_local! {
    /// The packed B block, and the rows of a generated B before packing.
    static PACK_B: std::cell::RefCell<(Vec<f32>, Vec<f32>)> =
        const { std::cell::RefCell::new((Vec::new(), Vec::new())) };
}

impl Block<'_> {
    /// # Safety
    /// `c` must point to C with at least (m - 1)·ldc + n elements, and no one else may access this block's
    /// rectangle of C during the call.
    pub(super) unsafe fn run(&self, c: SharedC) {
        if let Rhs::Shifted(s) = self.b {
            // SAFETY: forwarded from this function's contract.
            return unsafe { self.run_shifted(c, s) };
        }
        let nr = self.kernel.nr();
        // a generated B may say which of its rows are zero in a panel's columns: the tiles skip those
        let source = match self.b {
            Rhs::Rows(s) => Some(*s),
            _ => None,
        };
        let mut live = Vec::new();
        PACK_B.with(|buf| {
            let (pb, tmp) = &mut *buf.borrow_mut();
            for kb in self.k_blocks() {
                let (pc, kc) = (kb.pc, kb.kc);
                // a stored B is packed one panel at a time, just before its tiles (the panel is hot in L1
                // and A's panels keep L2); a generated B a whole block at a time (its rows are made in
                // pieces of the block's width)
                let per_panel = matches!(self.b, Rhs::View(_));
                let block = if per_panel {
                    std::ptr::null()
                } else {
                    pack_b(self.kernel, self.b, pc, kc, &self.cols, pb, tmp).as_ptr()
                };
                // B's NR-column panel (kc x NR, 16 KB on AVX2) stays in L1 while the A panels of all the
                // block's rows stream past it from L2
                for (jp, j0) in self.cols.clone().step_by(nr).enumerate() {
                    let w = nr.min(self.cols.end - j0);
                    let b = if per_panel {
                        pack_b(self.kernel, self.b, pc, kc, &(j0..j0 + w), pb, tmp).as_ptr()
                    } else {
                        // SAFETY: the packed block holds one kc x NR panel per NR columns of the block's
                        // columns, and `pb`, which owns it, is not touched again in this k block.
                        unsafe { block.add(jp * kc * nr) }
                    };
                    let skip =
                        source.is_some_and(|s| s.live_rows(j0..j0 + w, pc..pc + kc, &mut live));
                    // the kernel reads A's and B's packed rows at these steps: each must lie in the k block
                    // (a safe trait's answer is checked, not trusted)
                    assert!(
                        !skip || live.iter().all(|&q| (q as usize) < kc),
                        "packed GEMM: RowSource::live_rows listed a step past its k block"
                    );
                    let b = TileB {
                        b,
                        rows: std::ptr::null(),
                        b1: std::ptr::null(),
                        ks: if skip {
                            live.as_ptr()
                        } else {
                            std::ptr::null()
                        },
                        nks: live.len(),
                    };
                    // SAFETY: forwarded; b holds a packed kc x NR panel, and `live` (kept until the tiles are
                    // done) lists steps below kc (asserted above).
                    unsafe { self.column_tiles(c, kb, j0, w, b) };
                }
            }
        });
    }

    /// [`Block::run`] for a [`Shifted`] B: no packing; per k block, the block's NR-column tiles, each read as
    /// two halves (each inside one run), and under each tile all the block's row panels, reading B's rows in
    /// place. The same tiles' sums in the same order as a packed B, so the same bits.
    ///
    /// # Safety
    /// As [`Block::run`].
    pub(super) unsafe fn run_shifted(&self, c: SharedC, s: &Shifted) {
        let nr = self.kernel.nr();
        let half = nr / 2;
        let base = |j: usize| s.starts[j / s.run] + j % s.run;
        for kb in self.k_blocks() {
            for j0 in self.cols.clone().step_by(nr) {
                let w = nr.min(self.cols.end - j0);
                // a tile of one half (the end of n) reads its second half right after its first; both stay
                // inside data (check_shifted)
                let b1 = if w > half {
                    base(j0 + half)
                } else {
                    base(j0) + half
                };
                let b = TileB {
                    b: s.data[base(j0)..].as_ptr(),
                    rows: s.rows[kb.pc..kb.pc + kb.kc].as_ptr(),
                    b1: s.data[b1..].as_ptr(),
                    ks: std::ptr::null(),
                    nks: 0,
                };
                // SAFETY: forwarded; check_shifted bounds every row's two halves.
                unsafe { self.column_tiles(c, kb, j0, w, b) };
            }
        }
    }

    /// The block's k blocks: depth `KC` (the last shorter) and, since every earlier block is KC deep, A's
    /// panels of block `pc` at `pc · panels · MR`.
    pub(super) fn k_blocks(&self) -> impl Iterator<Item = KBlock> + '_ {
        let a_stride = self.m.div_ceil(self.kernel.mr()) * self.kernel.mr();
        (0..self.k).step_by(KC).map(move |pc| {
            let kc = KC.min(self.k - pc);
            KBlock {
                pc,
                kc,
                a_off: pc * a_stride,
                load: pc > 0 || self.acc,
                last: pc + kc == self.k,
            }
        })
    }

    /// The tiles of columns j0..j0 + w of k block `kb` for every row panel of the block, B's rows from `b`;
    /// the epilogue on the last k block.
    ///
    /// # Safety
    /// As [`Block::run`], with columns j0..j0 + w inside the block's, and `b` satisfying [`Tile`]'s contract
    /// for B at depth `kb.kc`.
    pub(super) unsafe fn column_tiles(
        &self,
        c: SharedC,
        kb: KBlock,
        j0: usize,
        w: usize,
        b: TileB,
    ) {
        let mr = self.kernel.mr();
        for i0 in self.rows.clone().step_by(mr) {
            let h = mr.min(self.m - i0);
            let tile = TileArgs {
                kc: kb.kc,
                a: self.pa[kb.a_off + (i0 / mr) * kb.kc * mr..].as_ptr(),
                b,
                load: kb.load,
                bias: if kb.last {
                    self.epi.bias.map(|b| &b[i0..i0 + h])
                } else {
                    None
                },
                relu: kb.last && self.epi.relu,
            };
            // SAFETY: the tile (i0.., j0..) of h x w lies inside this block's rectangle of C.
            unsafe { self.tile(tile, c.0.add(i0 * self.ldc + j0), h, w) };
        }
    }

    /// Runs the kernel on an h x w tile at `c`: a tile of full width straight into C (any h), a partial width
    /// through a full-size local buffer.
    ///
    /// # Safety
    /// `c` points to an h x w block of C with row stride ldc that only this call accesses.
    pub(super) unsafe fn tile(&self, t: TileArgs, c: *mut f32, h: usize, w: usize) {
        let nr = self.kernel.nr();
        let bias = t.bias.map_or(std::ptr::null(), |b| b.as_ptr());
        if w == nr {
            // full width: the kernel computes only the tile's h rows, straight into C
            let tile = Tile {
                kc: t.kc,
                a: t.a,
                b: t.b.b,
                rows: t.b.rows,
                b1: t.b.b1,
                ks: t.b.ks,
                nks: t.b.nks,
                c,
                ldc: self.ldc,
                load: t.load,
                bias,
                relu: t.relu,
            };
            // SAFETY: a holds kc·MR packed floats, b kc·NR (or NR at each row offset, checked by
            // check_shifted); c is the caller's h x NR block; bias has h floats.
            unsafe { run_tile(self.kernel, &tile, h) };
            return;
        }
        // a partial width goes through a full-width local buffer
        let mut buf = [0.0f32; 12 * 32];
        if t.load {
            for i in 0..h {
                for j in 0..w {
                    // SAFETY: (i, j) is inside the caller's h x w block.
                    buf[i * nr + j] = unsafe { *c.add(i * self.ldc + j) };
                }
            }
        }
        let tile = Tile {
            kc: t.kc,
            a: t.a,
            b: t.b.b,
            rows: t.b.rows,
            b1: t.b.b1,
            ks: t.b.ks,
            nks: t.b.nks,
            c: buf.as_mut_ptr(),
            ldc: nr,
            load: t.load,
            bias,
            relu: t.relu,
        };
        // SAFETY: buf holds h x NR ≤ 12 x 32 floats with row stride NR; a and b as above; bias has h floats.
        unsafe { run_tile(self.kernel, &tile, h) };
        for i in 0..h {
            for j in 0..w {
                // SAFETY: as above.
                unsafe { *c.add(i * self.ldc + j) = buf[i * nr + j] };
            }
        }
    }
}

/// One k block of a block's product.
#[derive(Clone, Copy)]
struct KBlock {
    pub(super) pc: usize,
    pub(super) kc: usize,
    /// Offset of the block's A panels in the packed A.
    pub(super) a_off: usize,
    /// Add to C (a later k block, or an accumulating product).
    pub(super) load: bool,
    /// The last k block: the epilogue applies.
    pub(super) last: bool,
}

/// Where a tile reads B (see [`Tile`]).
#[derive(Clone, Copy)]
struct TileB {
    /// A packed panel, or the first half's base of a [`Shifted`] B.
    pub(super) b: *const f32,
    /// Null for a packed B; B's row offsets for a [`Shifted`] one.
    pub(super) rows: *const usize,
    /// The second half's base for a [`Shifted`] B.
    pub(super) b1: *const f32,
    /// Null, or the k steps of the block the panel's tiles sum (the rest of B's rows are zero there).
    pub(super) ks: *const u32,
    /// How many steps `ks` lists.
    pub(super) nks: usize,
}

/// The per-tile arguments that vary inside a block.
struct TileArgs<'a> {
    pub(super) kc: usize,
    pub(super) a: *const f32,
    pub(super) b: TileB,
    pub(super) load: bool,
    pub(super) bias: Option<&'a [f32]>,
    pub(super) relu: bool,
}
