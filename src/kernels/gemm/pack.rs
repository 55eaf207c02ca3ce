//! Packing: A into `kc x MR` row panels once per call (alpha folded in, zero-padded), B into `kc x NR` column
//! panels per task, from a stored matrix ([`View`]) or generated rows ([`RowSource`], implicit im2col); a
//! [`Shifted`] B (a direct convolution) is read in place instead.

use super::kernel::{KC, Kernel};
#[cfg(target_arch = "x86_64")]
use super::{avx2, avx512};
use crate::kernels::tuning::PARALLEL_PACK;
use rayon::prelude::*;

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

/// The left operand packed into microkernel panels, reusable across products with the same A (a
/// convolution's weights across its batch items and im2col tiles).
pub struct PackedA {
    pub(super) kernel: Kernel,
    pub(super) m: usize,
    pub(super) k: usize,
    pub(super) data: Vec<f32>,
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

    pub(super) fn pack(kernel: Kernel, m: usize, k: usize, a: &ASource) -> Self {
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

pub(super) fn check_view(v: &View, rows: usize, cols: usize, name: &str) {
    if rows > 0 && cols > 0 {
        let last = (rows - 1) * v.rs + (cols - 1) * v.cs;
        assert!(
            last < v.data.len(),
            "gemm_packed: {name} view out of bounds"
        );
    }
}

/// Checks a shifted B against its k x n shape and the reads of its last tiles (see [`Shifted`]).
pub(super) fn check_shifted(s: &Shifted, k: usize, n: usize, nr: usize) {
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
pub(super) enum ASource<'a> {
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
/// scalar loop packs them all): `16·⌊kc / 16⌋` by [`avx512::pack_a12`] for the AVX-512 kernel's 12 rows,
/// `8·⌊kc / 8⌋` by [`avx2::pack_a6`] for the AVX2 kernel's 6.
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
            unsafe { avx512::pack_a12(&ptrs, kc / 16, alpha, d) };
            return kc / 16 * 16;
        }
        6 if Kernel::Avx2.is_supported() => {
            let ptrs: [*const f32; 6] = std::array::from_fn(|i| rows[i].as_ptr());
            // SAFETY: AVX is present (the AVX2 kernel's features, checked above); each row has kc ≥ 8·⌊kc / 8⌋
            // readable floats and dst 6·kc writable ones (asserted), and dst is not A.
            unsafe { avx2::pack_a6(&ptrs, kc / 8, alpha, d) };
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
pub(super) fn pack_b<'b>(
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
                            avx512::transpose16(s, b.cs, d, NR)
                        } else {
                            avx2::transpose8(s, b.cs, d, NR)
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
