//! GEMM for row-major buffers: `C = alpha * op(A) * op(B) (+ C)`.
//!
//! f32 products run on our packed microkernel ([`crate::kernels::gemm`]) when the CPU has AVX-512 or
//! AVX2 + FMA; f64 products, and f32 on other CPUs (or with `GO_N3RDET_GEMM=faer`), run on faer. Neither
//! splits the reduction dimension k by thread count, so the result is bit-identical for 1 and N threads
//! (guarded by a test).
//!
//! The packed f32 GEMM, one idea a file, kept apart as BLIS keeps its driver, microkernels and block sizes:
//! `kernel` (which microkernel, its tile), `microkernel` (the driver-kernel contracts), `avx512` and `avx2` (the
//! microkernels), `pack` (A and B panels), `driver` (the loop nest), `broadcast` (the broadcast product of the
//! conv path); the block sizes that are tuning, not contract, are in `kernels::tuning`.
//!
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

#[cfg(target_arch = "x86_64")]
mod avx2;
#[cfg(target_arch = "x86_64")]
mod avx512;
mod broadcast;
mod driver;
mod kernel;
mod microkernel;
mod pack;

pub use broadcast::{ChannelPanels, broadcast_conv};
pub use driver::{Epilogue, gemm_packed, gemm_prepacked};
pub use kernel::{KC, Kernel};
pub use pack::{PackedA, Rhs, RowSource, Shifted, View};

use faer::linalg::matmul::matmul;
use faer::mat::{MatMut, MatRef};
use faer::{Accum, Par};

use crate::tensor::Float;

/// The f32 GEMM in use, for `go-n3rdet info`: the packed kernel's name, or faer.
pub fn gemm_kernel_name() -> &'static str {
    Kernel::detected().map_or("faer (no AVX2+FMA, or GO_N3RDET_GEMM=faer)", Kernel::name)
}

/// `C (+)= alpha·op(A)·op(B)` on the packed kernel when it applies (f32, a kernel on this CPU, not
/// [`tall`]); false, with C untouched, otherwise.
#[allow(clippy::too_many_arguments)]
fn packed<T: Float>(
    m: usize,
    n: usize,
    k: usize,
    a: &[T],
    ta: bool,
    b: &[T],
    tb: bool,
    c: &mut [T],
    ldc: usize,
    acc: bool,
    alpha: T,
    par: Par,
) -> bool {
    let (Some(kernel), Some(a32), Some(b32), false) =
        (Kernel::detected(), as_f32(a), as_f32(b), tall(m, n))
    else {
        return false;
    };
    let c32 = as_f32_mut(c).expect("T is f32");
    let (av, bv) = (
        View::row_major(a32, m, k, ta),
        View::row_major(b32, k, n, tb),
    );
    let parallel = !matches!(par, Par::Seq);
    let alpha = alpha.as_f64() as f32;
    gemm_packed(
        kernel,
        m,
        n,
        k,
        alpha,
        av,
        bv,
        c32,
        ldc,
        acc,
        Epilogue::default(),
        parallel,
    );
    true
}

/// Tall, skinny products (an MLP layer over 262144 rows x 256 outputs) stay on faer: the packed kernel packs
/// all of A up front, a pass over A that only n / NR tiles reuse.
fn tall(m: usize, n: usize) -> bool {
    m > 8 * n
}

/// `s` as f32 when T is f32.
pub(crate) fn as_f32<T: Float>(s: &[T]) -> Option<&[f32]> {
    (std::any::TypeId::of::<T>() == std::any::TypeId::of::<f32>()).then(|| {
        // SAFETY: T is f32 (same TypeId), so the cast is the identity on the same memory and length.
        unsafe { std::slice::from_raw_parts(s.as_ptr() as *const f32, s.len()) }
    })
}

/// `s` as mutable f32 when T is f32.
pub(crate) fn as_f32_mut<T: Float>(s: &mut [T]) -> Option<&mut [f32]> {
    (std::any::TypeId::of::<T>() == std::any::TypeId::of::<f32>()).then(|| {
        // SAFETY: as in `as_f32`; the exclusive borrow of `s` is moved into the result.
        unsafe { std::slice::from_raw_parts_mut(s.as_mut_ptr() as *mut f32, s.len()) }
    })
}

/// `v` as a `Vec<T>` when T is f32.
pub(crate) fn from_f32_vec<T: Float>(v: Vec<f32>) -> Option<Vec<T>> {
    (std::any::TypeId::of::<T>() == std::any::TypeId::of::<f32>()).then(|| {
        let mut v = std::mem::ManuallyDrop::new(v);
        // SAFETY: T is f32 (same TypeId), so pointer, length, capacity and allocation layout are v's own, and
        // ownership moves: v is never dropped.
        unsafe { Vec::from_raw_parts(v.as_mut_ptr() as *mut T, v.len(), v.capacity()) }
    })
}

/// The parallelism to give faer: the current rayon pool's threads, or sequential when there is one.
pub fn gemm_par() -> Par {
    let n = rayon::current_num_threads();
    if n > 1 { Par::rayon(n) } else { Par::Seq }
}

/// Row-major GEMM. `a` holds op(A) as (m x k) row-major, or (k x m) row-major when `ta`; `b` holds op(B) as
/// (k x n) row-major, or (n x k) when `tb`. `c` is (m x n) row-major; with `acc` the product is added to it.
#[allow(clippy::too_many_arguments)]
pub fn gemm<T: Float>(
    m: usize,
    n: usize,
    k: usize,
    a: &[T],
    ta: bool,
    b: &[T],
    tb: bool,
    c: &mut [T],
    acc: bool,
    alpha: T,
    par: Par,
) {
    assert_eq!(a.len(), m * k, "gemm: lhs size");
    assert_eq!(b.len(), k * n, "gemm: rhs size");
    assert_eq!(c.len(), m * n, "gemm: dst size");
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !acc {
            c.iter_mut().for_each(|v| *v = T::zero());
        }
        return;
    }
    if packed(m, n, k, a, ta, b, tb, c, n, acc, alpha, par) {
        return;
    }
    let am = if ta {
        MatRef::from_row_major_slice(a, k, m).transpose()
    } else {
        MatRef::from_row_major_slice(a, m, k)
    };
    let bm = if tb {
        MatRef::from_row_major_slice(b, n, k).transpose()
    } else {
        MatRef::from_row_major_slice(b, k, n)
    };
    if k >= K_SPLIT_MIN && m * n <= K_SPLIT_MAX_OUTPUT && m > 1 && n > 1 {
        return gemm_split_k(c, acc, am, bm, alpha);
    }
    let cm = MatMut::from_row_major_slice_mut(c, m, n);
    // matrix-vector shapes run sequentially: faer splits the reduction of a vector product across threads,
    // which would make the bits depend on the thread count (and threading such small products does not pay)
    let par = if m == 1 || n == 1 { Par::Seq } else { par };
    matmul(
        cm,
        if acc { Accum::Add } else { Accum::Replace },
        am,
        bm,
        alpha,
        par,
    );
}

/// Reductions at least this long with a small output (a linear layer's weight gradient over many rows) are
/// split along k (see [`gemm_split_k`]).
const K_SPLIT_MIN: usize = 8192;
/// Largest output (m·n) that [`gemm_split_k`] takes: larger outputs already give every thread work.
const K_SPLIT_MAX_OUTPUT: usize = 1 << 18;
/// Number of k ranges of [`gemm_split_k`]; fixed, so the bits do not depend on the thread count.
const K_SPLITS: usize = 8;

/// C = alpha·A·B for a long reduction into a small C: faer parallelises over C only, so a (64 x 101) weight
/// gradient summed over 33k rows runs on one core. Here k is cut into [`K_SPLITS`] equal contiguous ranges,
/// each range's product is computed sequentially (in parallel across ranges), and the partial products are
/// added in range order: the same ranges and the same order at any thread count, so the result is
/// bit-identical for 1 and N threads.
fn gemm_split_k<T: Float>(c: &mut [T], acc: bool, a: MatRef<'_, T>, b: MatRef<'_, T>, alpha: T) {
    use rayon::prelude::*;
    let (m, k, n) = (a.nrows(), a.ncols(), b.ncols());
    let step = k.div_ceil(K_SPLITS);
    let partials: Vec<Vec<T>> = (0..K_SPLITS)
        .into_par_iter()
        .map(|r| {
            let (k0, k1) = ((r * step).min(k), ((r + 1) * step).min(k));
            let mut p = vec![T::zero(); m * n];
            if k1 > k0 {
                matmul(
                    MatMut::from_row_major_slice_mut(&mut p, m, n),
                    Accum::Replace,
                    a.subcols(k0, k1 - k0),
                    b.subrows(k0, k1 - k0),
                    alpha,
                    Par::Seq,
                );
            }
            p
        })
        .collect();
    if !acc {
        c.iter_mut().for_each(|v| *v = T::zero());
    }
    for p in &partials {
        c.iter_mut().zip(p).for_each(|(v, &x)| *v += x);
    }
}

/// Strided variant: `c` is an (m x n) block with row stride `ldc` (columns contiguous), e.g. a column tile of a
/// wider row-major matrix.
#[allow(clippy::too_many_arguments)]
pub fn gemm_into_strided<T: Float>(
    m: usize,
    n: usize,
    k: usize,
    a: &[T],
    ta: bool,
    b: &[T],
    tb: bool,
    c: &mut [T],
    ldc: usize,
    acc: bool,
    par: Par,
) {
    assert!(
        m == 0 || c.len() >= (m - 1) * ldc + n,
        "gemm_into_strided: dst too small"
    );
    if m == 0 || n == 0 {
        return;
    }
    if packed(m, n, k, a, ta, b, tb, c, ldc, acc, T::one(), par) {
        return;
    }
    let am = if ta {
        MatRef::from_row_major_slice(a, k, m).transpose()
    } else {
        MatRef::from_row_major_slice(a, m, k)
    };
    let bm = if tb {
        MatRef::from_row_major_slice(b, n, k).transpose()
    } else {
        MatRef::from_row_major_slice(b, k, n)
    };
    let cm = row_major_mut(c, m, n, ldc);
    matmul(
        cm,
        if acc { Accum::Add } else { Accum::Replace },
        am,
        bm,
        T::one(),
        par,
    );
}

/// A mutable (rows x cols) row-major view with row stride `ld` (columns contiguous).
///
/// Built as the transpose of a column-major view: faer 0.24.4's `from_row_major_slice_with_stride_mut` swaps
/// the two strides (it passes `(1, row_stride)`), which makes GEMM write outside the block.
pub fn row_major_mut<T: Float>(s: &mut [T], rows: usize, cols: usize, ld: usize) -> MatMut<'_, T> {
    let len = if rows == 0 || cols == 0 {
        0
    } else {
        (rows - 1) * ld + cols
    };
    MatMut::from_column_major_slice_with_stride_mut(&mut s[..len], cols, rows, ld.max(1))
        .transpose_mut()
}

/// Reference GEMM on `matrixmultiply` (row-major, no transposes): C = A·B for cross-checking faer.
pub fn gemm_matrixmultiply<T: Float>(m: usize, n: usize, k: usize, a: &[T], b: &[T]) -> Vec<T> {
    assert!(
        a.len() == m * k && b.len() == k * n,
        "gemm_matrixmultiply: sizes"
    );
    let mut c = vec![T::zero(); m * n];
    let (rsa, rsb, rsc) = (k as isize, n as isize, n as isize);
    // SAFETY: the pointers come from slices of exactly m*k, k*n and m*n elements, and the row/column strides
    // (k,1), (n,1), (n,1) address only elements inside them; T is f32 or f64, matching the called routine.
    unsafe {
        if T::NAME == "f32" {
            matrixmultiply::sgemm(
                m,
                k,
                n,
                1.0,
                a.as_ptr() as *const f32,
                rsa,
                1,
                b.as_ptr() as *const f32,
                rsb,
                1,
                0.0,
                c.as_mut_ptr() as *mut f32,
                rsc,
                1,
            );
        } else {
            matrixmultiply::dgemm(
                m,
                k,
                n,
                1.0,
                a.as_ptr() as *const f64,
                rsa,
                1,
                b.as_ptr() as *const f64,
                rsb,
                1,
                0.0,
                c.as_mut_ptr() as *mut f64,
                rsc,
                1,
            );
        }
    }
    c
}

/// A strided operand: element (i, j) is `data[i * rs + j * cs]`, with `rs == 1` or `cs == 1`.
#[derive(Clone, Copy)]
pub struct Operand<'a, T> {
    /// The elements.
    pub data: &'a [T],
    /// Row stride.
    pub rs: usize,
    /// Column stride.
    pub cs: usize,
}

impl<'a, T: Float> Operand<'a, T> {
    /// A row-major (rows x cols) block with row stride `ld`.
    pub fn rows(data: &'a [T], ld: usize) -> Self {
        Operand {
            data,
            rs: ld,
            cs: 1,
        }
    }

    /// The transpose of a row-major block with row stride `ld`.
    pub fn transposed(data: &'a [T], ld: usize) -> Self {
        Operand {
            data,
            rs: 1,
            cs: ld,
        }
    }

    fn faer(&self, rows: usize, cols: usize) -> MatRef<'a, T> {
        let need = |ld: usize, r: usize, c: usize| {
            if r == 0 || c == 0 {
                0
            } else {
                (r - 1) * ld + c
            }
        };
        if self.cs == 1 {
            MatRef::from_row_major_slice_with_stride(
                &self.data[..need(self.rs, rows, cols)],
                rows,
                cols,
                self.rs,
            )
        } else {
            assert_eq!(self.rs, 1, "gemm operand: one stride must be 1");
            MatRef::from_row_major_slice_with_stride(
                &self.data[..need(self.cs, cols, rows)],
                cols,
                rows,
                self.cs,
            )
            .transpose()
        }
    }

    fn view32(&self) -> Option<View<'a>> {
        as_f32(self.data).map(|data| View {
            data,
            rs: self.rs,
            cs: self.cs,
        })
    }
}

/// What a product's store applies to each element of C's row i: `relu(c + bias[i])`, either part optional.
/// The packed kernel applies it in its store; the faer path in a pass after the product, in the same order.
#[derive(Clone, Copy)]
pub struct RowEpilogue<'a, T> {
    /// Per-row bias (a conv's per-output-channel bias), length m.
    pub bias: Option<&'a [T]>,
    /// Clamp at zero after the bias (a conv followed by its ReLU).
    pub relu: bool,
}

impl<'a, T: Float> RowEpilogue<'a, T> {
    /// Nothing: the product as it is.
    pub const NONE: Self = RowEpilogue {
        bias: None,
        relu: false,
    };

    /// Only a bias (or nothing).
    pub fn bias(bias: Option<&'a [T]>) -> Self {
        RowEpilogue { bias, relu: false }
    }

    pub(crate) fn packed(self) -> Epilogue<'a> {
        Epilogue {
            bias: self.bias.map(|x| as_f32(x).expect("T is f32")),
            relu: self.relu,
        }
    }

    /// Applies it to the (m x n) block of C with row stride `ldc` (the faer path).
    fn apply(self, c: &mut [T], m: usize, n: usize, ldc: usize) {
        if self.bias.is_none() && !self.relu {
            return;
        }
        for i in 0..m {
            let b = self.bias.map(|b| b[i]);
            c[i * ldc..i * ldc + n].iter_mut().for_each(|v| {
                if let Some(b) = b {
                    *v += b;
                }
                // as `Tensor::relu`: zero unless positive (also for NaN)
                if self.relu {
                    *v = if *v > T::zero() { *v } else { T::zero() };
                }
            });
        }
    }
}

/// `C (+)= A·B + bias[row]` for strided operands, C (m x n) with row stride `ldc`: the packed kernel for f32
/// (bias fused in its store), faer otherwise.
#[allow(clippy::too_many_arguments)]
pub fn gemm_strided<T: Float>(
    m: usize,
    n: usize,
    k: usize,
    a: Operand<T>,
    b: Operand<T>,
    c: &mut [T],
    ldc: usize,
    acc: bool,
    bias: Option<&[T]>,
    par: Par,
) {
    Lhs::new(a, m, k).mul(n, b, c, ldc, acc, RowEpilogue::bias(bias), par);
}

/// A left operand prepared for several products (a convolution's weights over its batch items and tiles):
/// packed once for the f32 kernel.
pub struct Lhs<'a, T> {
    a: Operand<'a, T>,
    m: usize,
    k: usize,
    packed: Option<PackedA>,
}

impl<'a, T: Float> Lhs<'a, T> {
    /// Prepares A (m x k).
    pub fn new(a: Operand<'a, T>, m: usize, k: usize) -> Self {
        let packed = match (Kernel::detected(), a.view32()) {
            (Some(kernel), Some(v)) if m > 0 => Some(PackedA::new(kernel, m, k, 1.0, v)),
            _ => None,
        };
        Lhs { a, m, k, packed }
    }

    /// A left operand already packed for the f32 kernel (m and k are the packed A's); its products always run
    /// on the packed kernel, so no stored A is kept.
    pub fn from_packed(packed: PackedA) -> Self {
        let (m, k) = (packed.rows(), packed.depth());
        Lhs {
            a: Operand::rows(&[], k),
            m,
            k,
            packed: Some(packed),
        }
    }

    /// Whether A is packed for the f32 kernel (then [`Lhs::mul_generated`] applies).
    pub fn is_packed(&self) -> bool {
        self.packed.is_some()
    }

    /// `C (+)= A·B`, then `epi`, on the packed kernel, with B stored or generated on the fly (an im2col
    /// matrix that is never stored whole).
    ///
    /// # Panics
    /// If A is not packed (see [`Lhs::is_packed`]).
    #[allow(clippy::too_many_arguments)]
    pub fn mul_generated(
        &self,
        n: usize,
        b: Rhs,
        c: &mut [T],
        ldc: usize,
        acc: bool,
        epi: RowEpilogue<T>,
        par: Par,
    ) {
        let pa = self
            .packed
            .as_ref()
            .expect("mul_generated: A is not packed");
        if self.m == 0 || n == 0 {
            return;
        }
        let c32 = as_f32_mut(c).expect("T is f32");
        gemm_prepacked(
            pa,
            n,
            b,
            c32,
            ldc,
            acc,
            epi.packed(),
            !matches!(par, Par::Seq),
        );
    }

    /// `C (+)= A·B`, then `epi`; B (k x n), C (m x n) with row stride `ldc`.
    #[allow(clippy::too_many_arguments)]
    pub fn mul(
        &self,
        n: usize,
        b: Operand<T>,
        c: &mut [T],
        ldc: usize,
        acc: bool,
        epi: RowEpilogue<T>,
        par: Par,
    ) {
        let (m, k) = (self.m, self.k);
        if m == 0 || n == 0 {
            return;
        }
        if let (true, Some(bv)) = (self.is_packed(), b.view32()) {
            self.mul_generated(n, Rhs::View(bv), c, ldc, acc, epi, par);
            return;
        }
        let (am, bm) = (self.a.faer(m, k), b.faer(k, n));
        let accum = if acc { Accum::Add } else { Accum::Replace };
        if k == 0 && !acc {
            for i in 0..m {
                c[i * ldc..i * ldc + n].fill(T::zero());
            }
        } else if k > 0 {
            matmul(row_major_mut(c, m, n, ldc), accum, am, bm, T::one(), par);
        }
        epi.apply(c, m, n, ldc);
    }
}
