//! Reductions over axes: sum, mean, max and min (the latter pass the gradient to the arg-extremum, ties to the
//! lowest index). Every sum runs in a fixed order, independent of the thread count.

use rayon::prelude::*;

use crate::kernels::reduce::sum_axis_raw;
use crate::ops::broadcast::expand_raw;
use crate::tensor::shape::{norm_axis, numel, split_at_axis};
use crate::tensor::{Float, Tensor};

impl<T: Float> Tensor<T> {
    /// Sum of all elements (a scalar).
    pub fn sum_all(&self) -> Tensor<T> {
        let flat = self.reshape(&[self.numel()]);
        flat.sum_axis(0, false)
    }

    /// Mean of all elements (a scalar).
    pub fn mean_all(&self) -> Tensor<T> {
        let n = self.numel().max(1);
        self.sum_all().mul_scalar(1.0 / n as f64)
    }

    /// Sum over one axis.
    pub fn sum_axis(&self, axis: isize, keepdim: bool) -> Tensor<T> {
        let ax = norm_axis(axis, self.rank());
        let in_shape = self.shape().to_vec();
        let out = sum_axis_raw(self.data(), &in_shape, ax);
        let mut kshape = in_shape.clone();
        kshape[ax] = 1;
        let oshape = out_shape(&in_shape, ax, keepdim);
        Tensor::from_op(out, oshape, "sum", vec![self.clone()], move |g, _| {
            let e = expand_raw(g.data(), &kshape, &in_shape);
            vec![Some(Tensor::from_vec(e, &in_shape))]
        })
    }

    /// Sum over several axes.
    pub fn sum_axes(&self, axes: &[isize], keepdim: bool) -> Tensor<T> {
        let mut ax: Vec<usize> = axes.iter().map(|&a| norm_axis(a, self.rank())).collect();
        ax.sort_unstable();
        ax.dedup();
        let mut t = self.clone();
        for &a in ax.iter().rev() {
            t = t.sum_axis(a as isize, keepdim);
        }
        t
    }

    /// Mean over one axis.
    pub fn mean_axis(&self, axis: isize, keepdim: bool) -> Tensor<T> {
        let n = self.dim(axis).max(1);
        self.sum_axis(axis, keepdim).mul_scalar(1.0 / n as f64)
    }

    /// Mean over several axes.
    pub fn mean_axes(&self, axes: &[isize], keepdim: bool) -> Tensor<T> {
        let n: usize = axes.iter().map(|&a| self.dim(a)).product();
        self.sum_axes(axes, keepdim)
            .mul_scalar(1.0 / n.max(1) as f64)
    }

    /// Maximum over an axis; the gradient goes to the first index attaining it.
    pub fn max_axis(&self, axis: isize, keepdim: bool) -> Tensor<T> {
        self.extremum_axis(axis, keepdim, true)
    }

    /// Minimum over an axis; the gradient goes to the first index attaining it.
    pub fn min_axis(&self, axis: isize, keepdim: bool) -> Tensor<T> {
        self.extremum_axis(axis, keepdim, false)
    }

    /// Index of the maximum over an axis (first on ties), as usize values.
    pub fn argmax_axis(&self, axis: isize) -> Vec<usize> {
        let ax = norm_axis(axis, self.rank());
        arg_extremum(self.data(), self.shape(), ax, true)
    }

    fn extremum_axis(&self, axis: isize, keepdim: bool, is_max: bool) -> Tensor<T> {
        let ax = norm_axis(axis, self.rank());
        let in_shape = self.shape().to_vec();
        let (_, len, inner) = split_at_axis(&in_shape, ax);
        assert!(len > 0, "max/min over an empty axis");
        let idx = arg_extremum(self.data(), &in_shape, ax, is_max);
        let d = self.data();
        let vals: Vec<T> = idx
            .iter()
            .enumerate()
            .map(|(j, &k)| {
                let (o, i) = (j / inner, j % inner);
                d[(o * len + k) * inner + i]
            })
            .collect();
        let oshape = out_shape(&in_shape, ax, keepdim);
        Tensor::from_op(
            vals,
            oshape,
            if is_max { "max" } else { "min" },
            vec![self.clone()],
            move |g, _| {
                let mut gx = vec![T::zero(); numel(&in_shape)];
                for (j, &k) in idx.iter().enumerate() {
                    let (o, i) = (j / inner, j % inner);
                    gx[(o * len + k) * inner + i] = g.data()[j];
                }
                vec![Some(Tensor::from_vec(gx, &in_shape))]
            },
        )
    }
}

fn out_shape(shape: &[usize], ax: usize, keepdim: bool) -> Vec<usize> {
    let mut s = shape.to_vec();
    if keepdim {
        s[ax] = 1;
    } else {
        s.remove(ax);
    }
    s
}

/// Arg-max (or arg-min) over `ax` for every outer/inner position; ties resolve to the lowest index, NaN wins.
pub(crate) fn arg_extremum<T: Float>(
    d: &[T],
    shape: &[usize],
    ax: usize,
    is_max: bool,
) -> Vec<usize> {
    let (outer, len, inner) = split_at_axis(shape, ax);
    let mut idx = vec![0usize; outer * inner];
    idx.par_iter_mut()
        .with_min_len(256)
        .enumerate()
        .for_each(|(j, r)| {
            let (o, i) = (j / inner, j % inner);
            let mut best = d[o * len * inner + i];
            let mut bi = 0;
            for k in 1..len {
                let v = d[(o * len + k) * inner + i];
                if best.is_nan() {
                    break;
                }
                if v.is_nan() || (is_max && v > best) || (!is_max && v < best) {
                    best = v;
                    bi = k;
                }
            }
            *r = bi;
        });
    idx
}
