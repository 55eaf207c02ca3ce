//! Differentiable tensor ops. Each op computes its forward value and records one backward rule.
//!
//! Parallel loops split work into fixed-size chunks that do not depend on the thread count, and every
//! reduction sums in a fixed order, so results are bit-identical at any number of threads.

pub mod broadcast;
pub mod conv;
pub mod elementwise;
pub mod encoding;
pub mod fusion;
pub mod index;
pub mod linalg;
pub mod norm;
pub mod pool;
pub mod reduce;
pub mod sample;
pub mod scan;
pub mod shape_ops;
pub mod sort;

use crate::kernels::alloc::par_filled;
use crate::kernels::simd::Isa;

/// Elements per parallel chunk of an elementwise loop (fixed, so chunking never depends on the thread count).
pub(crate) const CHUNK: usize = 1 << 14;

/// `f` applied to each element, in parallel chunks for large inputs.
pub(crate) fn par_map<A: Copy + Sync, B: Copy + Send + Default>(
    a: &[A],
    f: impl Fn(A) -> B + Sync,
) -> Vec<B> {
    let (isa, f) = (Isa::current(), &f);
    par_filled(a.len(), CHUNK, |i, o: &mut [B]| {
        let x = &a[i * CHUNK..][..o.len()];
        isa.run(
            #[inline(always)]
            move || o.iter_mut().zip(x).for_each(|(o, &x)| *o = f(x)),
        )
    })
}

/// `f` applied pairwise to two equal-length slices, in parallel chunks for large inputs.
pub(crate) fn par_zip_map<A: Copy + Sync, B: Copy + Sync, C: Copy + Send + Default>(
    a: &[A],
    b: &[B],
    f: impl Fn(A, B) -> C + Sync,
) -> Vec<C> {
    assert_eq!(a.len(), b.len());
    let (isa, f) = (Isa::current(), &f);
    par_filled(a.len(), CHUNK, |i, o: &mut [C]| {
        let (x, y) = (&a[i * CHUNK..][..o.len()], &b[i * CHUNK..][..o.len()]);
        isa.run(
            #[inline(always)]
            move || {
                o.iter_mut()
                    .zip(x.iter().zip(y))
                    .for_each(|(o, (&x, &y))| *o = f(x, y))
            },
        )
    })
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
    let (isa, f) = (Isa::current(), &f);
    par_filled(a.len(), CHUNK, |i, o: &mut [D]| {
        let r = i * CHUNK..i * CHUNK + o.len();
        let (x, y, z) = (&a[r.clone()], &b[r.clone()], &c[r]);
        isa.run(
            #[inline(always)]
            move || {
                for (((o, &x), &y), &z) in o.iter_mut().zip(x).zip(y).zip(z) {
                    *o = f(x, y, z);
                }
            },
        )
    })
}
