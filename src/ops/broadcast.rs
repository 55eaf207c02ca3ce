//! NumPy broadcasting on raw buffers, both ways: [`expand_raw`] materialises a broadcast value, and
//! [`sum_to_shape`] sums a gradient back down to the shape that was broadcast (its backward rule).

use crate::kernels::reduce::sum_axis_raw;
use crate::tensor::Float;
use crate::tensor::shape::{broadcast_strides, for_each_strided, numel};

/// Materialises `data` (shape `src`) broadcast to shape `dst`.
pub(crate) fn expand_raw<T: Float>(data: &[T], src: &[usize], dst: &[usize]) -> Vec<T> {
    if src == dst {
        return data.to_vec();
    }
    let st = broadcast_strides(src, dst);
    let mut out = vec![T::zero(); numel(dst)];
    for_each_strided(dst, &st, |i, off| out[i] = data[off]);
    out
}

/// Sums a gradient of shape `from` down to the broadcast-compatible shape `to` (undoes broadcasting).
pub(crate) fn sum_to_shape<T: Float>(data: &[T], from: &[usize], to: &[usize]) -> Vec<T> {
    if from == to {
        return data.to_vec();
    }
    let off = from.len() - to.len();
    let mut cur = data.to_vec();
    let mut shape = from.to_vec();
    // reduce from the last axis backwards so axis indices stay valid
    for ax in (0..from.len()).rev() {
        let target = if ax < off { 1 } else { to[ax - off] };
        if shape[ax] != target {
            assert_eq!(target, 1, "sum_to_shape: {from:?} cannot reduce to {to:?}");
            cur = sum_axis_raw(&cur, &shape, ax);
            shape[ax] = 1;
        }
    }
    assert_eq!(cur.len(), numel(to));
    cur
}
