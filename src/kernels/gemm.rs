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
    let am = if ta { MatRef::from_row_major_slice(a, k, m).transpose() } else { MatRef::from_row_major_slice(a, m, k) };
    let bm = if tb { MatRef::from_row_major_slice(b, n, k).transpose() } else { MatRef::from_row_major_slice(b, k, n) };
    let cm = MatMut::from_row_major_slice_mut(c, m, n);
    matmul(cm, if acc { Accum::Add } else { Accum::Replace }, am, bm, alpha, par);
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
    assert!(m == 0 || c.len() >= (m - 1) * ldc + n, "gemm_into_strided: dst too small");
    if m == 0 || n == 0 {
        return;
    }
    let am = if ta { MatRef::from_row_major_slice(a, k, m).transpose() } else { MatRef::from_row_major_slice(a, m, k) };
    let bm = if tb { MatRef::from_row_major_slice(b, n, k).transpose() } else { MatRef::from_row_major_slice(b, k, n) };
    let cm = MatMut::from_row_major_slice_with_stride_mut(c, m, n, ldc);
    matmul(cm, if acc { Accum::Add } else { Accum::Replace }, am, bm, T::one(), par);
}
