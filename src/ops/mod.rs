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

use crate::kernels::simd::Isa;

/// Elements per parallel chunk of an elementwise loop (fixed, so chunking never depends on the thread count).
pub(crate) const CHUNK: usize = 1 << 14;

/// `f` applied to each element, in parallel chunks for large inputs.
pub(crate) fn par_map<A: Copy + Sync, B: Copy + Send + Default>(
    a: &[A],
    f: impl Fn(A) -> B + Sync,
) -> Vec<B> {
    let mut out = vec![B::default(); a.len()];
    let isa = Isa::current();
    let f = &f;
    let chunk = move |o: &mut [B], x: &[A]| {
        isa.run(
            #[inline(always)]
            move || o.iter_mut().zip(x).for_each(|(o, &x)| *o = f(x)),
        )
    };
    if a.len() <= CHUNK {
        chunk(&mut out, a);
    } else {
        out.par_chunks_mut(CHUNK)
            .zip(a.par_chunks(CHUNK))
            .for_each(|(o, x)| chunk(o, x));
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
    let isa = Isa::current();
    let f = &f;
    let chunk = move |o: &mut [C], x: &[A], y: &[B]| {
        isa.run(
            #[inline(always)]
            move || {
                o.iter_mut()
                    .zip(x.iter().zip(y))
                    .for_each(|(o, (&x, &y))| *o = f(x, y))
            },
        )
    };
    if a.len() <= CHUNK {
        chunk(&mut out, a, b);
    } else {
        out.par_chunks_mut(CHUNK)
            .zip(a.par_chunks(CHUNK).zip(b.par_chunks(CHUNK)))
            .for_each(|(o, (x, y))| chunk(o, x, y));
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
    let mut out = vec![D::default(); a.len()];
    let isa = Isa::current();
    let f = &f;
    out.par_chunks_mut(CHUNK)
        .zip(a.par_chunks(CHUNK).zip(b.par_chunks(CHUNK)))
        .zip(c.par_chunks(CHUNK))
        .for_each(|((o, (x, y)), z)| {
            isa.run(
                #[inline(always)]
                move || {
                    for (((o, &x), &y), &z) in o.iter_mut().zip(x).zip(y).zip(z) {
                        *o = f(x, y, z);
                    }
                },
            )
        });
    out
}
