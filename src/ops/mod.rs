//! Differentiable tensor ops. Each op computes its forward value and records one backward rule.
//!
//! Parallel loops split work into fixed-size chunks that do not depend on the thread count, and every
//! reduction sums in a fixed order, so results are bit-identical at any number of threads.

pub mod elementwise;
pub mod encoding;
pub mod index;
pub mod linalg;
pub mod reduce;
pub mod scan;
pub mod shape_ops;
pub mod sort;

use rayon::prelude::*;

/// Elements per parallel chunk of an elementwise loop (fixed, so chunking never depends on the thread count).
pub(crate) const CHUNK: usize = 1 << 14;

/// `f` applied to each element, in parallel chunks for large inputs.
pub(crate) fn par_map<A: Copy + Sync, B: Copy + Send + Default>(
    a: &[A],
    f: impl Fn(A) -> B + Sync,
) -> Vec<B> {
    let mut out = vec![B::default(); a.len()];
    if a.len() <= CHUNK {
        out.iter_mut().zip(a).for_each(|(o, &x)| *o = f(x));
    } else {
        out.par_chunks_mut(CHUNK)
            .zip(a.par_chunks(CHUNK))
            .for_each(|(o, x)| {
                o.iter_mut().zip(x).for_each(|(o, &x)| *o = f(x));
            });
    }
    out
}

/// `f` applied pairwise to two equal-length slices, in parallel chunks for large inputs.
pub(crate) fn par_zip_map<A: Copy + Sync, B: Copy + Sync, C: Copy + Send + Default>(
    a: &[A],
    b: &[B],
    f: impl Fn(A, B) -> C + Sync,
) -> Vec<C> {
    assert_eq!(a.len(), b.len());
    let mut out = vec![C::default(); a.len()];
    if a.len() <= CHUNK {
        out.iter_mut()
            .zip(a.iter().zip(b))
            .for_each(|(o, (&x, &y))| *o = f(x, y));
    } else {
        out.par_chunks_mut(CHUNK)
            .zip(a.par_chunks(CHUNK).zip(b.par_chunks(CHUNK)))
            .for_each(|(o, (x, y))| {
                o.iter_mut()
                    .zip(x.iter().zip(y))
                    .for_each(|(o, (&x, &y))| *o = f(x, y));
            });
    }
    out
}

/// `f` applied to three equal-length slices, in parallel chunks for large inputs.
pub(crate) fn par_zip3_map<
    A: Copy + Sync,
    B: Copy + Sync,
    C: Copy + Sync,
    D: Copy + Send + Default,
>(
    a: &[A],
    b: &[B],
    c: &[C],
    f: impl Fn(A, B, C) -> D + Sync,
) -> Vec<D> {
    assert!(a.len() == b.len() && b.len() == c.len());
    let mut out = Vec::new();
    (0..a.len())
        .into_par_iter()
        .with_min_len(CHUNK / 4)
        .map(|i| f(a[i], b[i], c[i]))
        .collect_into_vec(&mut out);
    out
}
