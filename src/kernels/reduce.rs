//! Raw reductions over one axis of a row-major buffer, in a fixed order (independent of the thread count).

use rayon::prelude::*;

use crate::tensor::Float;
use crate::tensor::shape::split_at_axis;

/// Block length for splitting one long sum into partial sums (combined in order).
const SUM_BLOCK: usize = 1 << 13;

/// Sums `data` (shape `shape`) over `axis`, returning the data of shape with that axis removed.
pub fn sum_axis_raw<T: Float>(data: &[T], shape: &[usize], axis: usize) -> Vec<T> {
    let (outer, len, inner) = split_at_axis(shape, axis);
    if inner == 1 {
        let mut out = vec![T::zero(); outer];
        if outer == 1 && len > SUM_BLOCK {
            let partial: Vec<T> = data
                .par_chunks(SUM_BLOCK)
                .map(|c| c.iter().fold(T::zero(), |a, &b| a + b))
                .collect();
            out[0] = partial.iter().fold(T::zero(), |a, &b| a + b);
        } else {
            out.par_iter_mut()
                .with_min_len(64)
                .enumerate()
                .for_each(|(o, r)| {
                    *r = data[o * len..(o + 1) * len]
                        .iter()
                        .fold(T::zero(), |a, &b| a + b);
                });
        }
        return out;
    }
    let mut out = vec![T::zero(); outer * inner];
    out.par_chunks_mut(inner).enumerate().for_each(|(o, row)| {
        for k in 0..len {
            let src = &data[(o * len + k) * inner..(o * len + k + 1) * inner];
            row.iter_mut().zip(src).for_each(|(r, &s)| *r += s);
        }
    });
    out
}
