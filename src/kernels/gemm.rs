//! GEMM on faer for row-major buffers: `C = alpha * op(A) * op(B) (+ C)`.
//!
//! faer never splits the reduction dimension k across threads, so the result is bit-identical for
//! `Par::Seq` and `Par::rayon(n)` (guarded by a test).

use faer::linalg::matmul::matmul;
use faer::mat::{MatMut, MatRef};
use faer::{Accum, Par};

use crate::tensor::Float;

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
