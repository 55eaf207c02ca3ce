//! Our own packed f32 GEMM: `C (+)= alpha · A · B` with a register-blocked FMA microkernel (AVX-512 or
//! AVX2 + FMA, chosen at run time), cache blocking for the shapes our convolutions produce, and a fused
//! epilogue (per-row bias, ReLU) applied in the microkernel's store. See docs/architecture.md "The packed
//! GEMM".
//!
//! Layout (BLIS's loop nest with the roles of A and B swapped, because our C is row-major and its long
//! dimension is n, the spatial positions):
//! - A (m x k) is packed once per call into panels of [`MR`] rows: for each k block of [`KC`], each panel is
//!   `kc x MR` contiguous (alpha folded in), zero-padded past m (≤ 12 KB).
//! - B (k x n) is packed per task into `NR`-column panels: a stored B one panel at a time, a generated one
//!   (implicit im2col) a `kc x nc` block (≤ 480 KB) at a time. The task walks the panels, and under each one
//!   all its row panels: the B panel (`kc x NR`, 16 KB on AVX2) stays in L1 while the A panels stream past
//!   it. A [`Shifted`] B (a direct convolution) is not packed at all.
//! - The microkernel sums one k block of an `MR x NR` tile of C in registers from zero, then adds it to C
//!   (prefetched during the loop) or stores it.
//!
//! Determinism: every element of C is `((C0 + S_0) + S_1) + …`, where S_b is block b's sum of
//! `alpha·a_ip·b_pj`, accumulated by FMA in increasing p from zero, and the k blocks sit at fixed multiples of
//! [`KC`]. Neither the thread count nor the tile an element falls in
//! changes that sequence, so the result is bit-identical at any thread count, and the AVX-512 and AVX2
//! kernels give the same bits as each other.

use crate::kernels::alloc::par_filled;
use rayon::prelude::*;
use std::sync::OnceLock;

/// Depth of one k block: a packed B panel (`KC x NR`) and an A panel (`KC x MR`) fit L1 together.
pub const KC: usize = 256;
/// Operands at least this large (m·k) are packed in parallel.
const PARALLEL_PACK: usize = 1 << 18;
/// Columns of C one task covers per B block (a multiple of both kernels' NR).
const NC: usize = 480;

/// The microkernel in use.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kernel {
    /// 12 x 32 tile, 24 zmm accumulators.
    Avx512,
    /// 6 x 16 tile, 12 ymm accumulators.
    Avx2,
}

impl Kernel {
    /// The best kernel this CPU runs, or None (then GEMM falls back to faer). `GO_N3RDET_GEMM=faer|avx2|avx512`
    /// overrides the choice (an unsupported request falls back to the detected one).
    pub fn detected() -> Option<Kernel> {
        static CHOICE: OnceLock<Option<Kernel>> = OnceLock::new();
        *CHOICE.get_or_init(|| {
            let best = Self::supported().into_iter().next();
            match std::env::var("GO_N3RDET_GEMM").as_deref() {
                Ok("faer") => None,
                Ok("avx2") if Self::Avx2.is_supported() => Some(Self::Avx2),
                _ => best,
            }
        })
    }

    /// Kernels this CPU can run, best first.
    pub fn supported() -> Vec<Kernel> {
        [Kernel::Avx512, Kernel::Avx2]
            .into_iter()
            .filter(|k| k.is_supported())
            .collect()
    }

    fn is_supported(self) -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            match self {
                Kernel::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
                Kernel::Avx2 => {
                    std::arch::is_x86_feature_detected!("avx2")
                        && std::arch::is_x86_feature_detected!("fma")
                }
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            let _ = self;
            false
        }
    }

    /// Tile rows.
    pub fn mr(self) -> usize {
        match self {
            Kernel::Avx512 => 12,
            Kernel::Avx2 => 6,
        }
    }

    /// Tile columns.
    pub fn nr(self) -> usize {
        match self {
            Kernel::Avx512 => 32,
            Kernel::Avx2 => 16,
        }
    }

    /// A short name for `go-n3rdet info`.
    pub fn name(self) -> &'static str {
        match self {
            Kernel::Avx512 => "AVX-512 12x32",
            Kernel::Avx2 => "AVX2+FMA 6x16",
        }
    }

    /// Runs the microkernel on the first `h` rows (1..=MR) of one tile; `IND`: B's rows are read in place
    /// through `t.rows`; `SKIP`: only the k steps listed in `t.ks` are summed (see [`Tile`]).
    ///
    /// # Safety
    /// `t` must satisfy the contract documented on [`Tile`] for `h` rows (with `t.rows` non-null iff `IND`, `t.ks`
    /// non-null iff `SKIP`, not both),
    /// and the CPU must support `self`.
    unsafe fn run<const IND: bool, const SKIP: bool>(self, t: &Tile, h: usize) {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: forwarded from this function's contract.
        unsafe {
            use x86::{tile_avx2 as t2, tile_avx512 as t5};
            match (self, h) {
                (Kernel::Avx512, 12) => t5::<12, IND, SKIP>(t),
                (Kernel::Avx512, 11) => t5::<11, IND, SKIP>(t),
                (Kernel::Avx512, 10) => t5::<10, IND, SKIP>(t),
                (Kernel::Avx512, 9) => t5::<9, IND, SKIP>(t),
                (Kernel::Avx512, 8) => t5::<8, IND, SKIP>(t),
                (Kernel::Avx512, 7) => t5::<7, IND, SKIP>(t),
                (Kernel::Avx512, 6) => t5::<6, IND, SKIP>(t),
                (Kernel::Avx512, 5) => t5::<5, IND, SKIP>(t),
                (Kernel::Avx512, 4) => t5::<4, IND, SKIP>(t),
                (Kernel::Avx512, 3) => t5::<3, IND, SKIP>(t),
                (Kernel::Avx512, 2) => t5::<2, IND, SKIP>(t),
                (Kernel::Avx512, 1) => t5::<1, IND, SKIP>(t),
                (Kernel::Avx2, 6) => t2::<6, IND, SKIP>(t),
                (Kernel::Avx2, 5) => t2::<5, IND, SKIP>(t),
                (Kernel::Avx2, 4) => t2::<4, IND, SKIP>(t),
                (Kernel::Avx2, 3) => t2::<3, IND, SKIP>(t),
                (Kernel::Avx2, 2) => t2::<2, IND, SKIP>(t),
                (Kernel::Avx2, 1) => t2::<1, IND, SKIP>(t),
                _ => unreachable!("tile height {h} out of range for {self:?}"),
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            let _ = (t, h);
            unreachable!("no packed kernel on this architecture")
        }
    }
}

/// A strided read-only matrix: element (i, j) is `data[i * rs + j * cs]`.
#[derive(Clone, Copy)]
pub struct View<'a> {
    /// The elements.
    pub data: &'a [f32],
    /// Row stride.
    pub rs: usize,
    /// Column stride.
    pub cs: usize,
}

impl<'a> View<'a> {
    /// The same elements read as the transpose.
    pub fn transpose(self) -> Self {
        View {
            data: self.data,
            rs: self.cs,
            cs: self.rs,
        }
    }

    /// A (rows x cols) operand stored row-major, or stored as its transpose (cols x rows, row-major) when `t`.
    pub fn row_major(data: &'a [f32], rows: usize, cols: usize, t: bool) -> Self {
        if t {
            View {
                data,
                rs: 1,
                cs: rows,
            }
        } else {
            View {
                data,
                rs: cols,
                cs: 1,
            }
        }
    }
}

/// Rows of a matrix produced on demand: an im2col matrix that is never stored whole (see
/// docs/architecture.md "The packed GEMM").
pub trait RowSource: Sync {
    /// Writes elements `cols` of row `r` into `dst` (`dst.len() == cols.len()`).
    fn row(&self, r: usize, cols: std::ops::Range<usize>, dst: &mut [f32]);

    /// Which of the rows `rows` may be non-zero somewhere in the columns `cols`: true with their offsets from
    /// `rows.start`, increasing, in `live`; false when all of them may be (`live` is then not read). A row left
    /// out must be exactly zero in every one of `cols`, and the product skips it. With finite A that gives the
    /// same bits as summing it: each skipped step would add an exact ±0 to a sum that started at +0
    /// (docs/architecture.md "The packed GEMM", padding taps skipped).
    fn live_rows(
        &self,
        cols: std::ops::Range<usize>,
        rows: std::ops::Range<usize>,
        live: &mut Vec<u32>,
    ) -> bool {
        let _ = (cols, rows, live);
        false
    }
}

/// The right operand B (k x n) of a packed product.
#[derive(Clone, Copy)]
pub enum Rhs<'a> {
    /// A stored strided matrix.
    View(View<'a>),
    /// B's rows come from the source: `B[p, j] = S[p, j]` (a convolution's im2col matrix).
    Rows(&'a dyn RowSource),
    /// B is the transpose of the source: `B[p, j] = S[j, p]` (colᵀ in a weight gradient).
    RowsTransposed(&'a dyn RowSource),
    /// B read in place, never packed (a direct convolution over a zero-padded input).
    Shifted(&'a Shifted<'a>),
}

/// A B operand whose rows are shifted windows of one buffer: `B[p, j] = data[rows[p] + base(j)]`, where the
/// columns come in runs of `run` (an output row or plane of a direct conv) and `base(j) = starts[j / run] + j % run`.
/// `run` is a multiple of NR/2 (a vector), so each half of a tile lies inside one run and the microkernel
/// loads it straight from `data` as NR/2 contiguous floats (see docs/architecture.md "The packed GEMM", direct
/// convolutions).
///
/// `data` must hold `max(rows) + max(starts) + run + NR/2` floats: the last tile of an n that is an odd number
/// of halves reads one vector past the last run (those lanes are dropped).
pub struct Shifted<'a> {
    /// The buffer all rows read from (a zero-padded conv input).
    pub data: &'a [f32],
    /// Offset of each of B's k rows.
    pub rows: &'a [usize],
    /// Columns per run.
    pub run: usize,
    /// Offset of each run's first column (n / run of them).
    pub starts: &'a [usize],
}

/// Rows of B generated at a time by [`Rhs::Rows`] before they are packed (a 16 x 480 block stays in L1).
const GEN_ROWS: usize = 16;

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
    fn apply(&self, i: usize, x: f32) -> f32 {
        let x = x + self.bias.map_or(0.0, |b| b[i]);
        if self.relu { x.max(0.0) } else { x }
    }
}

/// One microkernel call on the first h rows (h ≤ MR) of a tile: `c[i*ldc + j] (= or +=) Σ_p a[p*MR + i] ·
/// B_p[j]` for i < h, j < NR, then the epilogue if `bias` is non-null or `relu`. B's row p is `b + p*NR`
/// (packed), or, when `rows` is non-null (read in place, [`Shifted`]), its first NR/2 lanes are at
/// `b + rows[p]` and its last NR/2 at `b1 + rows[p]`.
///
/// With `ks` non-null, the tile sums only the `nks` k steps `ks[0] < ks[1] < … < kc` of its k block (the
/// other rows of B are zero in the tile's columns: the padding taps of a convolution), reading A's and B's
/// packed rows at those steps.
///
/// Contract: `a` points to `kc * MR` readable floats; `b` to `kc * NR` (packed), or `b + rows[p]` and
/// `b1 + rows[p]` each to NR/2 readable floats for every p < kc, `rows` to kc offsets; `c` to an `h x NR`
/// block with row stride `ldc` that is writable and not accessed by anyone else during the call; `bias` is
/// null or points to h readable floats.
struct Tile {
    kc: usize,
    a: *const f32,
    b: *const f32,
    rows: *const usize,
    /// With `rows`: the base of the tile's second half (lanes L..2L of B's rows).
    b1: *const f32,
    /// Null, or the `nks` k steps (increasing, each below kc) the tile sums.
    ks: *const u32,
    nks: usize,
    c: *mut f32,
    ldc: usize,
    load: bool,
    bias: *const f32,
    relu: bool,
}

/// A raw pointer to C shared by the tasks of one call; each task writes a disjoint rectangle of C.
#[derive(Clone, Copy)]
struct SharedC(*mut f32);
// SAFETY: the pointer is only dereferenced inside `gemm_packed`'s tasks, whose (row, column) rectangles of C
// are disjoint (a grid of row blocks x column chunks), and the borrow of C outlives the parallel loop.
unsafe impl Send for SharedC {}
unsafe impl Sync for SharedC {}

impl SharedC {
    /// The pointer `o` floats on (never dereferenced here).
    fn at(self, o: usize) -> *mut f32 {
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

/// The left operand packed into microkernel panels, reusable across products with the same A (a
/// convolution's weights across its batch items and im2col tiles).
pub struct PackedA {
    kernel: Kernel,
    m: usize,
    k: usize,
    data: Vec<f32>,
}

impl PackedA {
    /// Packs alpha·A (m x k) for `kernel`: `[k block][MR panel]`, each panel `kc x MR` (row i of the panel at
    /// offset i), zero past row m.
    pub fn new(kernel: Kernel, m: usize, k: usize, alpha: f32, a: View) -> Self {
        check_view(&a, m, k, "A");
        Self::pack(kernel, m, k, &ASource::View(alpha, a))
    }

    /// Packs the weights of a same-size conv's adjoint straight from the conv's weights `w` (cout x cin x kk):
    /// A (cin x cout·kk) with `A[c][o·kk + r] = w[o][c][kk - 1 - r]`, the input and output channels swapped and
    /// the kernel offsets reversed (see `conv_backward_data`), without storing that matrix first.
    pub fn flipped_transposed(
        kernel: Kernel,
        w: &[f32],
        cout: usize,
        cin: usize,
        kk: usize,
    ) -> Self {
        assert_eq!(w.len(), cout * cin * kk, "packed GEMM: conv weight size");
        Self::pack(kernel, cin, cout * kk, &ASource::Flipped { w, cin, kk })
    }

    fn pack(kernel: Kernel, m: usize, k: usize, a: &ASource) -> Self {
        assert!(
            kernel.is_supported(),
            "packed GEMM: {kernel:?} not supported by this CPU"
        );
        let data = match kernel {
            Kernel::Avx512 => pack_a_panels::<12>(m, k, a),
            Kernel::Avx2 => pack_a_panels::<6>(m, k, a),
        };
        PackedA { kernel, m, k, data }
    }

    /// Rows of A.
    pub fn rows(&self) -> usize {
        self.m
    }

    /// Columns of A (the reduction length).
    pub fn depth(&self) -> usize {
        self.k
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

fn check_view(v: &View, rows: usize, cols: usize, name: &str) {
    if rows > 0 && cols > 0 {
        let last = (rows - 1) * v.rs + (cols - 1) * v.cs;
        assert!(
            last < v.data.len(),
            "gemm_packed: {name} view out of bounds"
        );
    }
}

/// Checks a shifted B against its k x n shape and the reads of its last tiles (see [`Shifted`]).
fn check_shifted(s: &Shifted, k: usize, n: usize, nr: usize) {
    assert_eq!(
        s.rows.len(),
        k,
        "gemm_packed: shifted B has {} rows, k = {k}",
        s.rows.len()
    );
    assert!(
        s.run > 0 && s.starts.len() * s.run == n,
        "gemm_packed: shifted B's runs do not cover n = {n}"
    );
    assert_eq!(
        s.run % (nr / 2),
        0,
        "gemm_packed: shifted B's runs are not whole vectors"
    );
    let reach =
        s.rows.iter().max().unwrap_or(&0) + s.starts.iter().max().unwrap_or(&0) + s.run + nr / 2;
    assert!(
        reach <= s.data.len(),
        "gemm_packed: shifted B reads past its buffer"
    );
}

/// Where [`PackedA`] reads A: a strided view scaled by alpha, or a conv's weights read as its adjoint's
/// ([`PackedA::flipped_transposed`]).
enum ASource<'a> {
    View(f32, View<'a>),
    Flipped { w: &'a [f32], cin: usize, kk: usize },
}

/// [`PackedA::new`] for a compile-time panel height. Every entry is written once (A's, or zero past row m),
/// straight into the vector's unused capacity: a weight matrix of megabytes is not zero-filled first.
fn pack_a_panels<const MR: usize>(m: usize, k: usize, a: &ASource) -> Vec<f32> {
    use std::mem::MaybeUninit;
    let panels = m.div_ceil(MR);
    let len = panels * MR * k;
    let mut out: Vec<f32> = Vec::with_capacity(len);
    let spare = &mut out.spare_capacity_mut()[..len];
    // A whose columns are contiguous or evenly strided: packed column by column
    let by_columns = match a {
        ASource::View(alpha, v) if v.rs == 1 && v.cs != 1 => {
            pack_a_columns::<MR>(m, k, *alpha, v.data, 1, |q| q * v.cs, spare);
            true
        }
        &ASource::Flipped { w, cin, kk } => {
            // column q = o·kk + r reads w[o][c][kk - 1 - r] for rows c: kk apart from w[o][0][kk - 1 - r]
            let base = |q: usize| (q / kk) * cin * kk + kk - 1 - q % kk;
            pack_a_columns::<MR>(m, k, 1.0, w, kk, base, spare);
            true
        }
        _ => false,
    };
    if by_columns {
        // SAFETY: pack_a_columns writes every one of the first len elements (see there).
        unsafe { out.set_len(len) };
        return out;
    }
    // block pc starts at pc·panels·MR (blocks are kc·panels·MR long, kc = KC except the last)
    let mut off = 0;
    for pc in (0..k).step_by(KC) {
        let kc = KC.min(k - pc);
        let pack_panel = |(ip, dst): (usize, &mut [MaybeUninit<f32>])| {
            let h = MR.min(m - ip * MR);
            match a {
                ASource::View(alpha, v) if v.cs == 1 => {
                    // MR rows read side by side, each contiguously
                    let rows: Vec<&[f32]> = (0..h)
                        .map(|i| &v.data[(ip * MR + i) * v.rs + pc..][..kc])
                        .collect();
                    // whole panels: 16 (AVX-512) or 8 (AVX2) columns at a time by register transposes
                    let p0 = if h == MR {
                        pack_a_simd(&rows, *alpha, dst)
                    } else {
                        0
                    };
                    for (p, d) in dst.chunks_exact_mut(MR).enumerate().skip(p0) {
                        for (dv, row) in d.iter_mut().zip(&rows) {
                            dv.write(alpha * row[p]);
                        }
                        zero_rest(&mut d[h..]);
                    }
                }
                ASource::View(alpha, v) => {
                    for (p, d) in dst.chunks_exact_mut(MR).enumerate() {
                        let col = (pc + p) * v.cs;
                        for (i, dv) in d[..h].iter_mut().enumerate() {
                            dv.write(alpha * v.data[(ip * MR + i) * v.rs + col]);
                        }
                        zero_rest(&mut d[h..]);
                    }
                }
                ASource::Flipped { .. } => unreachable!("packed by columns above"),
            }
        };
        let block = &mut spare[off..off + kc * panels * MR];
        // large operands (a tall A, a weight gradient's dY chunk) are packed by all threads; each panel is
        // written by one task, so the result does not depend on the thread count
        if m * k >= PARALLEL_PACK {
            block
                .par_chunks_exact_mut(kc * MR)
                .enumerate()
                .for_each(pack_panel);
        } else {
            block
                .chunks_exact_mut(kc * MR)
                .enumerate()
                .for_each(pack_panel);
        }
        off += kc * panels * MR;
    }
    assert_eq!(off, len);
    // SAFETY: the k blocks tile 0..len (asserted), each block's panels tile the block, and `fill` writes all
    // kc·MR entries of its panel, so every one of the first len elements is initialised.
    unsafe { out.set_len(len) };
    out
}

/// [`pack_a_panels`] for an A whose column q holds `alpha · data[base(q) + c·stride]` in row c: a transposed
/// A (stride 1; a linear layer's dYᵀ in its weight gradient) or a conv's weights read as its adjoint's (stride
/// kk, [`PackedA::flipped_transposed`]). Each column is read once, in order, and dealt out to the panels, MR
/// floats to each, instead of each panel walking all of A at a stride (a 64 x 33213 dYᵀ read that way was
/// 8.5 MB in lines of 24 useful bytes, once per panel; a 512 x 512 x 3 x 3 conv's adjoint read that way took a
/// quarter of its dX's samples in a slow minute). k blocks are packed in parallel when A is large; each is
/// written by one task, so the result does not depend on the thread count.
fn pack_a_columns<const MR: usize>(
    m: usize,
    k: usize,
    alpha: f32,
    data: &[f32],
    stride: usize,
    base: impl Fn(usize) -> usize + Sync,
    spare: &mut [std::mem::MaybeUninit<f32>],
) {
    let panels = m.div_ceil(MR);
    let block_len = KC * panels * MR;
    let pack_block = |(b, block): (usize, &mut [std::mem::MaybeUninit<f32>])| {
        let pc = b * KC;
        let kc = block.len() / (panels * MR);
        for p in 0..kc {
            let b0 = base(pc + p);
            for ip in 0..panels {
                let h = MR.min(m - ip * MR);
                let d = &mut block[(ip * kc + p) * MR..][..MR];
                if stride == 1 {
                    let rows = &data[b0 + ip * MR..][..h];
                    for (dv, &x) in d.iter_mut().zip(rows) {
                        dv.write(alpha * x);
                    }
                } else {
                    let first = b0 + ip * MR * stride;
                    for (i, dv) in d[..h].iter_mut().enumerate() {
                        dv.write(alpha * data[first + i * stride]);
                    }
                }
                zero_rest(&mut d[h..]);
            }
        }
    };
    // every block but the last is KC deep, so the chunks of block_len are the k blocks, and their panels
    // (kc·MR each) and rows cover each chunk: all of spare is written
    assert_eq!(spare.len(), panels * MR * k);
    if m * k >= PARALLEL_PACK {
        spare
            .par_chunks_mut(block_len)
            .enumerate()
            .for_each(pack_block);
    } else {
        spare.chunks_mut(block_len).enumerate().for_each(pack_block);
    }
}

/// Packs the first columns of a whole panel (`rows`, each kc long) into `dst` (kc x MR) by register transposes
/// when the instruction set of MR's kernel is there, and returns how many columns it packed (0 otherwise: the
/// scalar loop packs them all): `16·⌊kc / 16⌋` by [`x86::pack_a12`] for the AVX-512 kernel's 12 rows,
/// `8·⌊kc / 8⌋` by [`x86::pack_a6`] for the AVX2 kernel's 6.
fn pack_a_simd(rows: &[&[f32]], alpha: f32, dst: &mut [std::mem::MaybeUninit<f32>]) -> usize {
    let (mr, kc) = (rows.len(), rows[0].len());
    assert!(rows.iter().all(|r| r.len() == kc) && dst.len() >= mr * kc);
    let d = dst.as_mut_ptr() as *mut f32;
    #[cfg(target_arch = "x86_64")]
    match mr {
        12 if Kernel::Avx512.is_supported() => {
            let ptrs: [*const f32; 12] = std::array::from_fn(|i| rows[i].as_ptr());
            // SAFETY: AVX-512F is present (checked above); each row has kc ≥ 16·⌊kc / 16⌋ readable floats and
            // dst 12·kc writable ones (asserted), and dst (the packed panel being built) is not A.
            unsafe { x86::pack_a12(&ptrs, kc / 16, alpha, d) };
            return kc / 16 * 16;
        }
        6 if Kernel::Avx2.is_supported() => {
            let ptrs: [*const f32; 6] = std::array::from_fn(|i| rows[i].as_ptr());
            // SAFETY: AVX is present (the AVX2 kernel's features, checked above); each row has kc ≥ 8·⌊kc / 8⌋
            // readable floats and dst 6·kc writable ones (asserted), and dst is not A.
            unsafe { x86::pack_a6(&ptrs, kc / 8, alpha, d) };
            return kc / 8 * 8;
        }
        _ => {}
    }
    let _ = (alpha, d);
    0
}

/// Zeroes a packed A panel's entries past row m.
fn zero_rest(d: &mut [std::mem::MaybeUninit<f32>]) {
    d.iter_mut().for_each(|v| {
        v.write(0.0);
    });
}

/// Packs rows pc..pc+kc and columns cols of B into NR-column panels, `kc x NR` each, zero past column n.
/// A generated B is first written into `tmp` a few rows (or, transposed, one panel) at a time, then packed
/// from there like a stored one, so both give the same bits.
fn pack_b<'b>(
    kernel: Kernel,
    b: &Rhs,
    pc: usize,
    kc: usize,
    cols: &std::ops::Range<usize>,
    buf: &'b mut Vec<f32>,
    tmp: &mut Vec<f32>,
) -> &'b [f32] {
    let nr = kernel.nr();
    let panels = cols.len().div_ceil(nr);
    let out = aligned(buf, panels * kc * nr);
    // every panel of the block is kc·NR long, also when only some of its rows are packed at a time
    let stride = kc * nr;
    let pack = |v: &View, pc: usize, kc: usize, cols: std::ops::Range<usize>, out: &mut [f32]| {
        match kernel {
            Kernel::Avx512 => pack_b_panels::<32>(v, pc, kc, &cols, out, stride),
            Kernel::Avx2 => pack_b_panels::<16>(v, pc, kc, &cols, out, stride),
        }
    };
    match b {
        Rhs::View(v) => pack(v, pc, kc, cols.clone(), out),
        Rhs::Rows(s) => {
            let w = cols.len();
            tmp.resize(GEN_ROWS * w, 0.0);
            for p0 in (0..kc).step_by(GEN_ROWS) {
                let h = GEN_ROWS.min(kc - p0);
                for (i, row) in tmp.chunks_exact_mut(w).take(h).enumerate() {
                    s.row(pc + p0 + i, cols.clone(), row);
                }
                let v = View {
                    data: &tmp[..h * w],
                    rs: w,
                    cs: 1,
                };
                pack(&v, 0, h, 0..w, &mut out[p0 * nr..]);
            }
        }
        Rhs::RowsTransposed(s) => {
            tmp.resize(nr * kc, 0.0);
            for (jp, j0) in cols.clone().step_by(nr).enumerate() {
                let w = nr.min(cols.end - j0);
                for (j, row) in tmp.chunks_exact_mut(kc).take(w).enumerate() {
                    s.row(j0 + j, pc..pc + kc, row);
                }
                let v = View {
                    data: &tmp[..w * kc],
                    rs: 1,
                    cs: kc,
                };
                pack(&v, 0, kc, 0..w, &mut out[jp * kc * nr..(jp + 1) * kc * nr]);
            }
        }
        Rhs::Shifted(_) => unreachable!("a shifted B is read in place (Block::run_shifted)"),
    }
    out
}

/// [`pack_b`] for a compile-time panel width (so that a full row of a panel is copied as a fixed-size array,
/// not through a `memmove` call): rows pc..pc+kc of panel jp go to `out[jp·stride..]`. Full panels of a
/// transposed source (the colᵀ of a conv's weight gradient) are packed by register transposes of the
/// instruction set of the kernel NR belongs to: only that kernel's blocks call this, and a kernel only runs on
/// a CPU that has its instruction set ([`PackedA::new`] asserts it).
fn pack_b_panels<const NR: usize>(
    b: &View,
    pc: usize,
    kc: usize,
    cols: &std::ops::Range<usize>,
    out: &mut [f32],
    stride: usize,
) {
    for jp in 0..cols.len().div_ceil(NR) {
        let dst = &mut out[jp * stride..jp * stride + kc * NR];
        let j0 = cols.start + jp * NR;
        let w = NR.min(cols.end - j0);
        if b.cs == 1 && w == NR {
            for (p, d) in dst.chunks_exact_mut(NR).enumerate() {
                let s = (pc + p) * b.rs + j0;
                let src: &[f32; NR] = b.data[s..s + NR].try_into().unwrap();
                let d: &mut [f32; NR] = d.try_into().unwrap();
                *d = *src;
            }
        } else if b.cs == 1 {
            for (p, d) in dst.chunks_exact_mut(NR).enumerate() {
                let s = (pc + p) * b.rs + j0;
                d[..w].copy_from_slice(&b.data[s..s + w]);
                d[w..].fill(0.0);
            }
        } else {
            // transposed source: the rows 0..p0 of a full panel by register transposes (16 x 16 on AVX-512,
            // 8 x 8 on AVX2), the rest by walking each column of B along its own storage (rs = 1 in the
            // common case)
            let t = if NR == 32 { 16 } else { 8 };
            let simd = cfg!(target_arch = "x86_64") && b.rs == 1 && w == NR;
            let p0 = if simd { kc - kc % t } else { 0 };
            if p0 > 0 {
                // the last block's last source row: column j0 + NR - 1 of B, rows pc + p0 - t .. pc + p0
                assert!((j0 + NR - 1) * b.cs + pc + p0 <= b.data.len());
            }
            for p in (0..p0).step_by(t) {
                for h in (0..NR).step_by(t) {
                    // the block's t source rows are B's columns j0 + h.., each t contiguous floats from s
                    let (s, d) = (
                        b.data[(j0 + h) * b.cs + pc + p..].as_ptr(),
                        dst[p * NR + h..].as_mut_ptr(),
                    );
                    #[cfg(target_arch = "x86_64")]
                    // SAFETY: the CPU has the instruction set of NR's kernel (see above: AVX-512F for NR = 32,
                    // AVX2 for NR = 16); the source rows are in bounds (asserted above for the panel's
                    // last block), the destination rows p..p + t at columns h..h + t lie inside this panel
                    // (p + t ≤ kc, h + t ≤ NR), and `out` is not `b`.
                    unsafe {
                        if t == 16 {
                            x86::transpose16(s, b.cs, d, NR)
                        } else {
                            x86::transpose8(s, b.cs, d, NR)
                        }
                    };
                    #[cfg(not(target_arch = "x86_64"))]
                    let _ = (s, d);
                }
            }
            for j in 0..w {
                let base = (j0 + j) * b.cs + pc * b.rs;
                if b.rs == 1 {
                    let src = &b.data[base + p0..base + kc];
                    for (d, &v) in dst[p0 * NR..].chunks_exact_mut(NR).zip(src) {
                        d[j] = v;
                    }
                } else {
                    for p in 0..kc {
                        dst[p * NR + j] = b.data[base + p * b.rs];
                    }
                }
            }
            dst.chunks_exact_mut(NR).for_each(|r| r[w..].fill(0.0));
        }
    }
}

/// A `len`-float window of `buf` that starts on a 64-byte boundary, so that the kernels'
/// vector loads of packed B never straddle two cache lines. The contents are whatever `buf` held.
fn aligned(buf: &mut Vec<f32>, len: usize) -> &mut [f32] {
    const LANES: usize = 16;
    if buf.len() < len + LANES {
        buf.resize(len + LANES, 0.0);
    }
    let off = buf.as_ptr().align_offset(64).min(LANES);
    &mut buf[off..off + len]
}

/// One block of C (rows x columns) computed by one task.
struct Block<'a> {
    kernel: Kernel,
    m: usize,
    k: usize,
    rows: std::ops::Range<usize>,
    cols: std::ops::Range<usize>,
    pa: &'a [f32],
    b: &'a Rhs<'a>,
    ldc: usize,
    acc: bool,
    epi: Epilogue<'a>,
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
    unsafe fn run(&self, c: SharedC) {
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
    unsafe fn run_shifted(&self, c: SharedC, s: &Shifted) {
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
    fn k_blocks(&self) -> impl Iterator<Item = KBlock> + '_ {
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
    unsafe fn column_tiles(&self, c: SharedC, kb: KBlock, j0: usize, w: usize, b: TileB) {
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
    unsafe fn tile(&self, t: TileArgs, c: *mut f32, h: usize, w: usize) {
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

/// [`Kernel::run`] with B packed, read in place when `t.rows` is non-null, or at the k steps `t.ks` when that is
/// non-null.
///
/// # Safety
/// As [`Kernel::run`].
unsafe fn run_tile(kernel: Kernel, t: &Tile, h: usize) {
    // SAFETY: forwarded.
    unsafe {
        match (t.rows.is_null(), t.ks.is_null()) {
            (true, true) => kernel.run::<false, false>(t, h),
            (true, false) => kernel.run::<false, true>(t, h),
            _ => kernel.run::<true, false>(t, h),
        }
    }
}

/// One k block of a block's product.
#[derive(Clone, Copy)]
struct KBlock {
    pc: usize,
    kc: usize,
    /// Offset of the block's A panels in the packed A.
    a_off: usize,
    /// Add to C (a later k block, or an accumulating product).
    load: bool,
    /// The last k block: the epilogue applies.
    last: bool,
}

/// Where a tile reads B (see [`Tile`]).
#[derive(Clone, Copy)]
struct TileB {
    /// A packed panel, or the first half's base of a [`Shifted`] B.
    b: *const f32,
    /// Null for a packed B; B's row offsets for a [`Shifted`] one.
    rows: *const usize,
    /// The second half's base for a [`Shifted`] B.
    b1: *const f32,
    /// Null, or the k steps of the block the panel's tiles sum (the rest of B's rows are zero there).
    ks: *const u32,
    /// How many steps `ks` lists.
    nks: usize,
}

/// The per-tile arguments that vary inside a block.
struct TileArgs<'a> {
    kc: usize,
    a: *const f32,
    b: TileB,
    load: bool,
    bias: Option<&'a [f32]>,
    relu: bool,
}

/// Tile rows (output positions) of the broadcast product ([`broadcast_conv`]).
const BR: usize = 12;
/// Tile columns (output channels) of the broadcast product: two AVX-512 vectors.
const BC: usize = 32;
/// Most (tile, panel) pairs one task of the broadcast product covers (their running sums: 1.5 KB each).
const BROADCAST_TASK_TILES: usize = 64;

/// A (m x k) as the broadcast product's right operand ([`broadcast_conv`]): panels of [`BC`] rows, each stored
/// k-major (`[panel][k][BC]`, row j of a panel at lane j), zero past row m.
pub struct ChannelPanels {
    m: usize,
    k: usize,
    data: Vec<f32>,
}

impl ChannelPanels {
    /// The panels of the m x (items·p) matrix whose column `b·p + o` is position o of item b in `a` (items, m,
    /// p): element (i, b·p + o) is `a[(b·m + i)·p + o]` (a conv's output gradient, position-major). Blocks of
    /// 16 channels x 16 positions go through a register transpose; the rest one by one.
    pub fn from_items(a: &[f32], items: usize, m: usize, p: usize) -> Self {
        assert_eq!(
            a.len(),
            items * m * p,
            "channel panels: a is not items x m x p"
        );
        let k = items * p;
        let simd = cfg!(target_arch = "x86_64") && Kernel::Avx512.is_supported();
        // each panel zeroed (the rows past m) and filled by one task
        let data = par_filled(m.div_ceil(BC) * k * BC, k * BC, |q, panel: &mut [f32]| {
            for b in 0..items {
                let dst = &mut panel[b * p * BC..(b + 1) * p * BC];
                for half in 0..2 {
                    let c0 = q * BC + 16 * half;
                    let nch = 16.min(m.saturating_sub(c0));
                    let row = |j: usize| &a[(b * m + c0 + j) * p..(b * m + c0 + j + 1) * p];
                    let whole = if simd && nch == 16 { p / 16 * 16 } else { 0 };
                    for o0 in (0..whole).step_by(16) {
                        let src: [*const f32; 16] =
                            std::array::from_fn(|j| row(j)[o0..o0 + 16].as_ptr());
                        let out =
                            dst[o0 * BC + 16 * half..(o0 + 15) * BC + 16 * half + 16].as_mut_ptr();
                        // SAFETY: each source row is a 16-float slice of a, and destination row r is
                        // floats (o0 + r)·BC + 16·half .. + 16 of this panel's item block, inside the slice
                        // `out` starts (row 15 ends at its end); a and the panels do not overlap. AVX-512F
                        // was checked.
                        #[cfg(target_arch = "x86_64")]
                        unsafe {
                            x86::transpose16_rows(&src, out, BC)
                        };
                        #[cfg(not(target_arch = "x86_64"))]
                        let _ = (src, out);
                    }
                    for j in 0..nch {
                        for (o, &v) in row(j).iter().enumerate().skip(whole) {
                            dst[o * BC + 16 * half + j] = v;
                        }
                    }
                }
            }
        });
        ChannelPanels { m, k, data }
    }

    /// The panels of a same-size conv's adjoint weights, straight from the conv's weights `w` (cout x cin x
    /// kk): the cin x cout·kk matrix with element (c, o·kk + r) = `w[o][c][kk - 1 - r]` (as
    /// [`PackedA::flipped_transposed`]). Each panel reads, for each o, its 32 input channels' kk taps as one
    /// contiguous block of w, and writes them as one contiguous block of the panel (from_fn's element by
    /// element walk read w at a stride: ResNet-18's layer4 dX on the broadcast path 8.2-17.1 -> 7.1-12.4 ms).
    pub fn flipped(w: &[f32], cout: usize, cin: usize, kk: usize) -> Self {
        assert_eq!(w.len(), cout * cin * kk, "channel panels: conv weight size");
        let k = cout * kk;
        // each panel zeroed (the rows past m) and filled by one task
        let data = par_filled(cin.div_ceil(BC) * k * BC, k * BC, |q, panel: &mut [f32]| {
            let (c0, nch) = (q * BC, BC.min(cin - q * BC));
            for (o, dst) in panel.chunks_exact_mut(kk * BC).enumerate() {
                let src = &w[(o * cin + c0) * kk..][..nch * kk];
                for (j, taps) in src.chunks_exact(kk).enumerate() {
                    for (r, &v) in taps.iter().enumerate() {
                        dst[(kk - 1 - r) * BC + j] = v;
                    }
                }
            }
        });
        ChannelPanels { m: cin, k, data }
    }

    /// The panels of the m x k matrix whose element (i, p) is `a(i, p)`.
    pub fn from_fn(m: usize, k: usize, a: impl Fn(usize, usize) -> f32 + Sync) -> Self {
        // each panel zeroed (the rows past m) and filled by one task
        let data = par_filled(m.div_ceil(BC) * k * BC, k * BC, |q, panel: &mut [f32]| {
            for (p, lanes) in panel.chunks_exact_mut(BC).enumerate() {
                for (j, v) in lanes.iter_mut().enumerate().take(m.saturating_sub(q * BC)) {
                    *v = a(q * BC + j, p);
                }
            }
        });
        ChannelPanels { m, k, data }
    }
}

/// A convolution as `Y_b = W · col(x_b)` computed with the roles of the tile turned (docs/architecture.md "The
/// packed GEMM", broadcast convolutions): each tile is [`BR`] output positions x [`BC`] output channels, the
/// positions' inputs are broadcast straight from `x` and the weights are the vectors. Output position o of
/// item b reads, at k step p, `x[b·item + pos[o] + rows[p]]`, so no im2col row is made and no B is packed; the
/// positions of a tile need not be contiguous in x (they cross output rows and strides freely). y is (items, m,
/// P = pos.len()), each tile stored transposed into its channels' rows, then `epi` per channel.
///
/// Bits: every element is `((S_0 + S_1) + …)` over the k blocks at multiples of [`KC`], each summed by FMA in
/// increasing p from zero, then the epilogue: the sums and order of the packed GEMM of W with the im2col
/// matrix, independent of the thread count.
///
/// The output is a new vector of `items` items, not zeroed first: the tiles and their panels write every (item,
/// channel, position) of it exactly once.
#[allow(clippy::too_many_arguments)]
pub fn broadcast_conv(
    w: &ChannelPanels,
    x: &[f32],
    item: usize,
    rows: &[usize],
    pos: &[usize],
    items: usize,
    epi: Epilogue,
    parallel: bool,
) -> Vec<f32> {
    let n = items * w.m * pos.len();
    let mut y = Vec::with_capacity(n);
    // SAFETY: y has capacity for n = items·m·P floats. After the call every one of them is written: the tasks
    // cover all items x tiles, each tile's positions t0 .. t0 + h cover 0..P, and for each tile every panel
    // stores its nch channels (all m); a panic unwinds with y's length still 0.
    unsafe {
        broadcast_conv_raw(w, x, item, rows, pos, y.as_mut_ptr(), items, epi, parallel);
        y.set_len(n);
    }
    y
}

/// The body of [`broadcast_conv`]: writes the items·m·P floats at `y`.
///
/// # Safety
/// `y` is valid for writes of `items · m · P` floats, and nothing else accesses them during the call.
#[allow(clippy::too_many_arguments)]
unsafe fn broadcast_conv_raw(
    w: &ChannelPanels,
    x: &[f32],
    item: usize,
    rows: &[usize],
    pos: &[usize],
    y: *mut f32,
    items: usize,
    epi: Epilogue,
    parallel: bool,
) {
    let (m, k, p) = (w.m, w.k, pos.len());
    assert!(
        Kernel::Avx512.is_supported(),
        "broadcast conv: AVX-512 not supported by this CPU"
    );
    assert_eq!(
        rows.len(),
        k,
        "broadcast conv: {} rows for k = {k}",
        rows.len()
    );
    if m == 0 || p == 0 || items == 0 {
        return;
    }
    let reach =
        (items - 1) * item + rows.iter().max().unwrap_or(&0) + pos.iter().max().unwrap_or(&0);
    assert!(
        k == 0 || reach < x.len(),
        "broadcast conv: x is read past its end"
    );
    if let Some(bias) = epi.bias {
        assert_eq!(bias.len(), m, "broadcast conv: bias length");
    }
    let tiles = p.div_ceil(BR);
    let total = items * tiles;
    let threads = if parallel {
        rayon::current_num_threads()
    } else {
        1
    };
    // a task is a range of consecutive tiles under every panel of channels (their running sums ≤ 96 KB), k
    // block by k block: the range's inputs for one k block are read from L1/L2 by all panels, each panel's
    // block (32 KB) by all tiles
    let panels = m.div_ceil(BC);
    let per_task = balanced_task_size(total, (BROADCAST_TASK_TILES / panels).max(1), threads);
    let yc = SharedC(y);
    let run = |range: usize| {
        let qs = 0..panels;
        let first = range * per_task;
        let count = per_task.min(total - first);
        // tile u of the task: item, first position, height, and where its positions' inputs are
        let place = |u: usize| {
            let t = first + u;
            let (b, t0) = (t / tiles, (t % tiles) * BR);
            let h = BR.min(p - t0);
            let xb = &x[b * item..];
            let px: [*const f32; BR] =
                std::array::from_fn(|i| xb[pos[t0 + i.min(h - 1)]..].as_ptr());
            (b, t0, h, px)
        };
        let places: Vec<_> = (0..count).map(place).collect();
        // the running sums of the task's (panel, tile) pairs, not zeroed first: the first k block stores the
        // first h rows of each whole (`load` false), and only those rows are read, by later blocks and the
        // store. With k = 0 there is no k block, and the sums are zeros.
        let len = qs.len() * count * BR * BC;
        let mut acc = Box::<[f32]>::new_uninit_slice(len);
        if k == 0 {
            acc.iter_mut().for_each(|v| _ = v.write(0.0));
        }
        // one k block (≤ 32 KB of each panel) at a time, under every tile of the task
        for pc in (0..k).step_by(KC) {
            let kc = KC.min(k - pc);
            for (qi, q) in qs.clone().enumerate() {
                let panel = &w.data[q * k * BC..(q + 1) * k * BC];
                for (u, &(_, _, h, px)) in places.iter().enumerate() {
                    let tile = BroadcastTile {
                        kc,
                        px,
                        rows: rows[pc..pc + kc].as_ptr(),
                        w: panel[pc * BC..(pc + kc) * BC].as_ptr(),
                        acc: acc[(qi * count + u) * BR * BC..].as_mut_ptr().cast(),
                        load: pc > 0,
                    };
                    // SAFETY: the tile satisfies BroadcastTile's contract for h rows: px[i] + rows[p] is
                    // inside x (checked above: reach < x.len()), w has kc·BC floats, acc BR·BC; AVX-512 is
                    // supported.
                    unsafe { run_broadcast(&tile, h) };
                }
            }
        }
        for (qi, q) in qs.enumerate() {
            let nch = BC.min(m - q * BC);
            let mut bias = [0.0f32; BC];
            if let Some(b) = epi.bias {
                bias[..nch].copy_from_slice(&b[q * BC..q * BC + nch]);
            }
            for (u, &(b, t0, h, _)) in places.iter().enumerate() {
                let out = (b * m + q * BC) * p + t0;
                // SAFETY: channel rows q·BC.. + nch of item b, columns t0..t0 + h, lie inside y
                // (items·m·P floats); this task is the only writer of its tiles' columns (tiles are disjoint
                // position ranges). The store reads the pair's first h rows of sums, written by the first k
                // block (or zeroed when k = 0).
                unsafe {
                    x86::store_broadcast_tile(
                        acc[(qi * count + u) * BR * BC..].as_ptr().cast(),
                        h,
                        bias.as_ptr(),
                        epi.bias.is_some(),
                        epi.relu,
                        yc.at(out),
                        p,
                        nch,
                    )
                };
            }
        }
    };
    let tasks = total.div_ceil(per_task);
    if threads > 1 {
        (0..tasks).into_par_iter().for_each(run);
    } else {
        (0..tasks).for_each(run);
    }
}

/// Tiles per task when `total` tiles are split into tasks of at most `cap`, on `threads` threads: as many
/// tasks as the cap asks for, rounded up to a multiple of the threads, and the tiles shared evenly among them.
/// (With 144 tiles of at most 32 — the neck's 64-channel weight gradient — five tasks kept one thread busy
/// for three while the other ran two.) Each tile's whole sum runs inside one task, so how the tiles are
/// grouped never changes a bit and may follow the thread count. `gemm_prepacked` rounds its column chunks up to
/// a multiple of the threads for the same reason; it splits NR-wide panels, not tiles, and only when there are
/// more chunks than threads, so the two rules stay apart.
fn balanced_task_size(total: usize, cap: usize, threads: usize) -> usize {
    let tasks = total.div_ceil(cap).next_multiple_of(threads.max(1));
    total.div_ceil(tasks).clamp(1, cap)
}

/// One call of the broadcast kernel on the first h positions (h ≤ [`BR`]): for i < h, j < [`BC`],
/// `acc[i·BC + j] (= or += if load) Σ_p px[i][rows[p]] · w[p·BC + j]`.
///
/// Contract: `px[i] + rows[p]` is readable for i < h, p < kc; `w` points to kc·BC readable floats; `acc` to
/// BR·BC writable floats not accessed elsewhere during the call.
struct BroadcastTile {
    kc: usize,
    px: [*const f32; BR],
    rows: *const usize,
    w: *const f32,
    acc: *mut f32,
    load: bool,
}

/// Runs the broadcast kernel for tile height h.
///
/// # Safety
/// `t` satisfies [`BroadcastTile`]'s contract for h rows (1 ≤ h ≤ BR) and the CPU supports AVX-512F.
unsafe fn run_broadcast(t: &BroadcastTile, h: usize) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: forwarded from this function's contract.
    unsafe {
        use x86::broadcast_avx512 as k;
        match h {
            12 => k::<12>(t),
            11 => k::<11>(t),
            10 => k::<10>(t),
            9 => k::<9>(t),
            8 => k::<8>(t),
            7 => k::<7>(t),
            6 => k::<6>(t),
            5 => k::<5>(t),
            4 => k::<4>(t),
            3 => k::<3>(t),
            2 => k::<2>(t),
            1 => k::<1>(t),
            _ => unreachable!("broadcast tile height {h}"),
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (t, h);
        unreachable!("no broadcast kernel on this architecture")
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{BroadcastTile, Tile};
    use std::arch::x86_64::*;

    /// One register-tile kernel: H ≤ MR rows (a panel's last tile may have fewer) x two vectors of LANES
    /// columns, `2·H` accumulators, one broadcast A element and two B vectors per FMA pair. Written once for
    /// both instruction sets; `prefetch_next` adds one L2 prefetch of the next row panel's A per k step
    /// (docs/architecture.md "The packed GEMM", the next A panel).
    macro_rules! tile_kernel {
        ($(#[$doc:meta])* $name:ident, $feature:literal, $mr:literal, $lanes:literal, $zero:ident, $load:ident,
         $store:ident, $set1:ident, $fma:ident, $add:ident, $max:ident, $prefetch_next:literal) => {
            $(#[$doc])*
            ///
            /// # Safety
            /// The CPU supports the target features, and `t` satisfies [`Tile`]'s contract.
            #[target_feature(enable = $feature)]
            pub unsafe fn $name<const H: usize, const IND: bool, const SKIP: bool>(t: &Tile) {
                const MR: usize = $mr;
                const { assert!(H >= 1 && H <= MR) };
                const L: usize = $lanes;
                // SAFETY (whole body): every pointer offset stays inside the extents Tile's contract
                // guarantees: a + q·MR + i < kc·MR (i < H ≤ MR; q is p < kc, or ks[p] < kc for p < nks),
                // b + q·2L + 2L ≤ kc·2L (packed) or
                // b + rows[p] + L and b1 + rows[p] + L readable (IND, rows + p < kc), c + i·ldc + 2L ≤ the tile's H rows,
                // bias + i < H.
                unsafe {
                    let mut c0 = [$zero(); H];
                    let mut c1 = [$zero(); H];
                    // C is read only after the k loop (C + Σ), so its rows, usually far apart in memory, are
                    // fetched while the loop runs instead of stalling its start
                    if t.load {
                        for i in 0..H {
                            _mm_prefetch::<_MM_HINT_T0>(t.c.add(i * t.ldc) as *const i8);
                            _mm_prefetch::<_MM_HINT_T0>(t.c.add(i * t.ldc + L) as *const i8);
                        }
                    }
                    // the next row panel's A (the next tile's, kc·MR floats on in the packed A), one line per
                    // step into L2: the first pass over a k block's A panels then does not wait on memory.
                    // Prefetches never fault, so the address past the last panel is harmless (wrapping_add:
                    // it is never dereferenced)
                    let next = t.a.wrapping_add(t.kc * MR);
                    let steps = if SKIP { t.nks } else { t.kc };
                    for p in 0..steps {
                        // the packed row this step reads: p, or the p-th listed step when skipping
                        let q = if SKIP { *t.ks.add(p) as usize } else { p };
                        if $prefetch_next {
                            _mm_prefetch::<_MM_HINT_T1>(next.wrapping_add(q * MR) as *const i8);
                        }
                        let (b0, b1) = if IND {
                            let r = *t.rows.add(p);
                            ($load(t.b.add(r)), $load(t.b1.add(r)))
                        } else {
                            let b = t.b.add(q * 2 * L);
                            ($load(b), $load(b.add(L)))
                        };
                        let a = t.a.add(q * MR);
                        for i in 0..H {
                            let av = $set1(*a.add(i));
                            c0[i] = $fma(av, b0, c0[i]);
                            c1[i] = $fma(av, b1, c1[i]);
                        }
                    }
                    if t.load {
                        for i in 0..H {
                            c0[i] = $add($load(t.c.add(i * t.ldc)), c0[i]);
                            c1[i] = $add($load(t.c.add(i * t.ldc + L)), c1[i]);
                        }
                    }
                    if !t.bias.is_null() {
                        for i in 0..H {
                            let bv = $set1(*t.bias.add(i));
                            c0[i] = $add(c0[i], bv);
                            c1[i] = $add(c1[i], bv);
                        }
                    }
                    if t.relu {
                        let z = $zero();
                        for i in 0..H {
                            c0[i] = $max(c0[i], z);
                            c1[i] = $max(c1[i], z);
                        }
                    }
                    for i in 0..H {
                        $store(t.c.add(i * t.ldc), c0[i]);
                        $store(t.c.add(i * t.ldc + L), c1[i]);
                    }
                }
            }
        };
    }

    tile_kernel!(
        /// 12 x 32 tile on AVX-512: 24 zmm accumulators.
        tile_avx512, "avx512f", 12, 16, _mm512_setzero_ps, _mm512_loadu_ps, _mm512_storeu_ps,
        _mm512_set1_ps, _mm512_fmadd_ps, _mm512_add_ps, _mm512_max_ps, true
    );
    tile_kernel!(
        /// 6 x 16 tile on AVX2 + FMA: 12 ymm accumulators.
        tile_avx2, "avx2,fma", 6, 8, _mm256_setzero_ps, _mm256_loadu_ps, _mm256_storeu_ps,
        _mm256_set1_ps, _mm256_fmadd_ps, _mm256_add_ps, _mm256_max_ps, false
    );

    /// Writes the transpose of an 8 x 8 block: source row j is the 8 floats at `src + j·ld_src`, and destination
    /// row q (the source's column q) goes to the 8 floats at `dst + q·ld_dst`. Three shuffle stages (32-bit and
    /// 64-bit interleaves within 128-bit lanes, then the lanes) instead of 64 scalar stores.
    ///
    /// # Safety
    /// The CPU supports AVX; `src + j·ld_src .. + 8` is readable and `dst + q·ld_dst .. + 8` writable for
    /// j, q < 8, and the two do not overlap.
    #[target_feature(enable = "avx")]
    pub unsafe fn transpose8(src: *const f32, ld_src: usize, dst: *mut f32, ld_dst: usize) {
        // SAFETY (whole body): every load and store is one of the 8-float rows the contract names.
        unsafe {
            let r: [__m256; 8] = std::array::from_fn(|j| _mm256_loadu_ps(src.add(j * ld_src)));
            for (q, v) in transposed8(r).into_iter().enumerate() {
                _mm256_storeu_ps(dst.add(q * ld_dst), v);
            }
        }
    }

    /// Packs `blocks` x 8 columns of 6 rows of A into a 6-row A panel (column p's 6 entries at `dst + 6·p`), each
    /// scaled by `alpha`: per 8 columns, 6 row loads, a register transpose (two zero rows below) and 8 stores.
    /// Row i's columns are the floats at `rows[i]`, `rows[i] + 1`, ... Columns 0..7 of a block are stored 8
    /// lanes wide in order, each store's 2 surplus lanes landing on the next column's first 2 entries before
    /// that column's own store overwrites them; the last column is stored as 4 + 2 lanes, so nothing is
    /// written past the block.
    ///
    /// # Safety
    /// The CPU supports AVX; `rows[i] .. + 8·blocks` is readable for i < 6 and `dst .. + 6·8·blocks` writable,
    /// not overlapping any row.
    #[target_feature(enable = "avx")]
    pub unsafe fn pack_a6(rows: &[*const f32; 6], blocks: usize, alpha: f32, dst: *mut f32) {
        let a = _mm256_set1_ps(alpha);
        // SAFETY (whole body): block t reads columns 8t..8t + 8 of each row and writes floats 48t..48t + 48 of
        // dst: column q < 7's store covers 48t + 6q .. + 8 ≤ 48t + 44, the last one 48t + 42 .. + 6.
        unsafe {
            for t in 0..blocks {
                let mut r = [_mm256_setzero_ps(); 8];
                for (i, row) in rows.iter().enumerate() {
                    r[i] = _mm256_mul_ps(a, _mm256_loadu_ps(row.add(8 * t)));
                }
                let c = transposed8(r);
                let d = dst.add(48 * t);
                for (q, &v) in c[..7].iter().enumerate() {
                    _mm256_storeu_ps(d.add(6 * q), v);
                }
                _mm_storeu_ps(d.add(42), _mm256_castps256_ps128(c[7]));
                _mm_store_sd(
                    d.add(46) as *mut f64,
                    _mm_castps_pd(_mm256_extractf128_ps::<1>(c[7])),
                );
            }
        }
    }

    /// The transpose of 8 rows of 8 floats held in registers (row q of the result is column q of `r`), by three
    /// shuffle stages (32-bit and 64-bit interleaves within 128-bit lanes, then the lanes).
    #[target_feature(enable = "avx")]
    #[inline]
    fn transposed8(r: [__m256; 8]) -> [__m256; 8] {
        // per 128-bit lane, rows a = 2i, b = 2i + 1: t[2i] = (a0 b0 a1 b1), t[2i + 1] = (a2 b2 a3 b3)
        let mut t = [_mm256_setzero_ps(); 8];
        for i in 0..4 {
            t[2 * i] = _mm256_unpacklo_ps(r[2 * i], r[2 * i + 1]);
            t[2 * i + 1] = _mm256_unpackhi_ps(r[2 * i], r[2 * i + 1]);
        }
        // u[4g + c], per lane: rows 4g..4g + 4 at column c (lane 0) and c + 4 (lane 1)
        let mut u = [_mm256_setzero_ps(); 8];
        for g in 0..2 {
            let (t0, t1, t2, t3) = (t[4 * g], t[4 * g + 1], t[4 * g + 2], t[4 * g + 3]);
            u[4 * g] = _mm256_shuffle_ps::<0x44>(t0, t2);
            u[4 * g + 1] = _mm256_shuffle_ps::<0xee>(t0, t2);
            u[4 * g + 2] = _mm256_shuffle_ps::<0x44>(t1, t3);
            u[4 * g + 3] = _mm256_shuffle_ps::<0xee>(t1, t3);
        }
        // 0x20 joins the low lanes of rows 0..4 and 4..8 (columns 0..4), 0x31 the high ones (columns 4..8)
        let mut out = [_mm256_setzero_ps(); 8];
        for c in 0..4 {
            out[c] = _mm256_permute2f128_ps::<0x20>(u[c], u[4 + c]);
            out[c + 4] = _mm256_permute2f128_ps::<0x31>(u[c], u[4 + c]);
        }
        out
    }

    /// Writes the transpose of a 16 x 16 block: source row j is the 16 floats at `src + j·ld_src`, and
    /// destination row q (the source's column q) goes to the 16 floats at `dst + q·ld_dst`.
    ///
    /// # Safety
    /// The CPU supports AVX-512F; `src + j·ld_src .. + 16` is readable and `dst + q·ld_dst .. + 16` writable for
    /// j, q < 16, and the two do not overlap.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn transpose16(src: *const f32, ld_src: usize, dst: *mut f32, ld_dst: usize) {
        let rows = std::array::from_fn(|j| src.wrapping_add(j * ld_src));
        // SAFETY: forwarded from this function's contract (row j is src + j·ld_src).
        unsafe { transpose16_rows(&rows, dst, ld_dst) }
    }

    /// [`transpose16`] with the 16 source rows anywhere: row j is the 16 floats at `src[j]`.
    ///
    /// # Safety
    /// The CPU supports AVX-512F; `src[j] .. + 16` is readable and `dst + q·ld_dst .. + 16` writable for j,
    /// q < 16, and the two do not overlap.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn transpose16_rows(src: &[*const f32; 16], dst: *mut f32, ld_dst: usize) {
        // SAFETY (whole body): every load and store is one of the 16-float rows the contract names.
        unsafe {
            let mut r = [_mm512_setzero_ps(); 16];
            for (r, &s) in r.iter_mut().zip(src) {
                *r = _mm512_loadu_ps(s);
            }
            for (q, v) in transposed16(r).into_iter().enumerate() {
                _mm512_storeu_ps(dst.add(q * ld_dst), v);
            }
        }
    }

    /// Packs `blocks` x 16 columns of 12 rows of A into a 12-row A panel (column p's 12 entries at `dst + 12·p`),
    /// each scaled by `alpha`: per 16 columns, 12 row loads, a register transpose (four zero rows below) and 16
    /// stores of 12 lanes. Row i's columns are the floats at `rows[i]`, `rows[i] + 1`, ...
    ///
    /// # Safety
    /// The CPU supports AVX-512F; `rows[i] .. + 16·blocks` is readable for i < 12 and `dst .. + 12·16·blocks`
    /// writable, not overlapping any row.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn pack_a12(rows: &[*const f32; 12], blocks: usize, alpha: f32, dst: *mut f32) {
        let a = _mm512_set1_ps(alpha);
        // SAFETY (whole body): block t reads columns 16t..16t + 16 of each row and writes floats
        // 192t..192t + 192 of dst (the last store's 16 lanes end at 192t + 15·12 + 16 ≤ 192t + 196, but only
        // its first 12 are written: the mask), inside the extents the contract names.
        unsafe {
            for t in 0..blocks {
                let mut r = [_mm512_setzero_ps(); 16];
                for (i, row) in rows.iter().enumerate() {
                    r[i] = _mm512_mul_ps(a, _mm512_loadu_ps(row.add(16 * t)));
                }
                for (q, v) in transposed16(r).into_iter().enumerate() {
                    _mm512_mask_storeu_ps(dst.add(192 * t + 12 * q), 0x0fff, v);
                }
            }
        }
    }

    /// The transpose of 16 rows of 16 floats held in registers (row q of the result is column q of `r`), by
    /// three shuffle stages (32-bit, 64-bit and 128-bit interleaves).
    #[target_feature(enable = "avx512f")]
    #[inline]
    fn transposed16(r: [__m512; 16]) -> [__m512; 16] {
        // per 128-bit lane: t[2i] = (a0 b0 a1 b1), t[2i + 1] = (a2 b2 a3 b3) of rows a = 2i, b = 2i + 1
        let mut t = [_mm512_setzero_ps(); 16];
        for i in 0..8 {
            t[2 * i] = _mm512_unpacklo_ps(r[2 * i], r[2 * i + 1]);
            t[2 * i + 1] = _mm512_unpackhi_ps(r[2 * i], r[2 * i + 1]);
        }
        // u[4g + c], lane l: rows 4g..4g + 4 at column 4l + c
        let mut u = [_mm512_setzero_ps(); 16];
        let lo = |a: __m512, b: __m512| {
            _mm512_castpd_ps(_mm512_unpacklo_pd(_mm512_castps_pd(a), _mm512_castps_pd(b)))
        };
        let hi = |a: __m512, b: __m512| {
            _mm512_castpd_ps(_mm512_unpackhi_pd(_mm512_castps_pd(a), _mm512_castps_pd(b)))
        };
        for g in 0..4 {
            let (t0, t1, t2, t3) = (t[4 * g], t[4 * g + 1], t[4 * g + 2], t[4 * g + 3]);
            u[4 * g] = lo(t0, t2);
            u[4 * g + 1] = hi(t0, t2);
            u[4 * g + 2] = lo(t1, t3);
            u[4 * g + 3] = hi(t1, t3);
        }
        // 0x88 takes 128-bit lanes (a0, a2, b0, b2), 0xdd takes (a1, a3, b1, b3)
        let mut out = [_mm512_setzero_ps(); 16];
        for c in 0..4 {
            let v0 = _mm512_shuffle_f32x4::<0x88>(u[c], u[4 + c]);
            let v1 = _mm512_shuffle_f32x4::<0xdd>(u[c], u[4 + c]);
            let w0 = _mm512_shuffle_f32x4::<0x88>(u[8 + c], u[12 + c]);
            let w1 = _mm512_shuffle_f32x4::<0xdd>(u[8 + c], u[12 + c]);
            out[c] = _mm512_shuffle_f32x4::<0x88>(v0, w0);
            out[c + 8] = _mm512_shuffle_f32x4::<0xdd>(v0, w0);
            out[c + 4] = _mm512_shuffle_f32x4::<0x88>(v1, w1);
            out[c + 12] = _mm512_shuffle_f32x4::<0xdd>(v1, w1);
        }
        out
    }

    /// The broadcast conv kernel ([`super::broadcast_conv`]): H positions x 32 channels, 2·H zmm accumulators;
    /// per k step one broadcast per position (each from its own place in x) and two weight vectors.
    ///
    /// # Safety
    /// The CPU supports AVX-512F, and `t` satisfies [`BroadcastTile`]'s contract for H rows.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn broadcast_avx512<const H: usize>(t: &BroadcastTile) {
        const { assert!(H >= 1 && H <= 12) };
        // SAFETY (whole body): px[i] + rows[p] (i < H, p < kc) and w + 32p .. + 32 are readable, acc + 32i .. +
        // 32 (i < H ≤ 12) writable: the contract.
        unsafe {
            let mut c0 = [_mm512_setzero_ps(); H];
            let mut c1 = [_mm512_setzero_ps(); H];
            let px: [*const f32; H] = std::array::from_fn(|i| t.px[i]);
            for p in 0..t.kc {
                let r = *t.rows.add(p);
                let w = t.w.add(p * 32);
                let (b0, b1) = (_mm512_loadu_ps(w), _mm512_loadu_ps(w.add(16)));
                for i in 0..H {
                    // one asm block per position: the broadcast and its two FMAs stay together (left to
                    // itself the compiler hoists all H broadcasts and spills accumulators to make room)
                    std::arch::asm!(
                        "vbroadcastss {a}, dword ptr [{p} + 4*{r}]",
                        "vfmadd231ps {c0}, {a}, {b0}",
                        "vfmadd231ps {c1}, {a}, {b1}",
                        a = out(zmm_reg) _,
                        p = in(reg) px[i],
                        r = in(reg) r,
                        b0 = in(zmm_reg) b0,
                        b1 = in(zmm_reg) b1,
                        c0 = inout(zmm_reg) c0[i],
                        c1 = inout(zmm_reg) c1[i],
                        options(readonly, nostack, preserves_flags),
                    );
                }
            }
            for i in 0..H {
                let d = t.acc.add(32 * i);
                if t.load {
                    c0[i] = _mm512_add_ps(_mm512_loadu_ps(d), c0[i]);
                    c1[i] = _mm512_add_ps(_mm512_loadu_ps(d.add(16)), c1[i]);
                }
                _mm512_storeu_ps(d, c0[i]);
                _mm512_storeu_ps(d.add(16), c1[i]);
            }
        }
    }

    /// Stores a broadcast tile (`acc`: h rows of 32 channels) into its channels' rows of y, transposed: channel j
    /// < nch gets `relu?(acc[i][j] + bias[j])` (bias if `add_bias`) at `y + j·ldy + i` for i < h.
    ///
    /// # Safety
    /// The CPU supports AVX-512F; `acc` has 12·32 readable floats, `bias` 32, and `y + j·ldy .. + h` is writable
    /// for j < nch ≤ 32 and h ≤ 12.
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    pub unsafe fn store_broadcast_tile(
        acc: *const f32,
        h: usize,
        bias: *const f32,
        add_bias: bool,
        relu: bool,
        y: *mut f32,
        ldy: usize,
        nch: usize,
    ) {
        let mask: __mmask16 = ((1u32 << h) - 1) as __mmask16;
        // SAFETY (whole body): reads acc rows i < 12 and bias + 16·half .. + 16, writes h lanes of rows j < nch.
        unsafe {
            for half in 0..2 {
                if 16 * half >= nch {
                    break;
                }
                let bv = _mm512_loadu_ps(bias.add(16 * half));
                let mut r = [_mm512_setzero_ps(); 16];
                for (i, v) in r.iter_mut().enumerate().take(h) {
                    let mut x = _mm512_loadu_ps(acc.add(32 * i + 16 * half));
                    if add_bias {
                        x = _mm512_add_ps(x, bv);
                    }
                    if relu {
                        x = _mm512_max_ps(x, _mm512_setzero_ps());
                    }
                    *v = x;
                }
                for (q, v) in transposed16(r)
                    .into_iter()
                    .enumerate()
                    .take(nch - 16 * half)
                {
                    _mm512_mask_storeu_ps(y.add((16 * half + q) * ldy), mask, v);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::balanced_task_size;

    /// Tasks of at most the cap cover every tile and come in a multiple of the threads where the tiles
    /// divide evenly: the neck's 64-channel weight gradient (144 tiles of at most 32) makes six tasks of 24 on
    /// two threads, not five of 32; 17 tiles of at most 4 make six tasks, not five.
    #[test]
    fn broadcast_tasks_are_shared_evenly() {
        let tasks = |total: usize, cap: usize, threads: usize| {
            total.div_ceil(balanced_task_size(total, cap, threads))
        };
        assert_eq!(balanced_task_size(144, 32, 2), 24);
        assert_eq!(tasks(144, 32, 2), 6);
        assert_eq!(tasks(17, 4, 2), 6);
        assert_eq!(tasks(5, 32, 2), 2);
        assert_eq!(tasks(2134, 32, 2), 67);
        for total in 1..400 {
            for cap in [1, 2, 5, 16, 32, 64] {
                for threads in [1, 2, 3, 8] {
                    let per = balanced_task_size(total, cap, threads);
                    assert!((1..=cap).contains(&per), "{total} {cap} {threads}: {per}");
                    assert!(tasks(total, cap, threads) >= total.div_ceil(cap));
                    assert_eq!(
                        balanced_task_size(total, cap, 1),
                        total.div_ceil(total.div_ceil(cap))
                    );
                }
            }
        }
    }
}
