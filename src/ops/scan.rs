//! Cumulative sum and product along an axis, inclusive or exclusive (the NeRF transmittance uses the
//! exclusive product).

use crate::tensor::shape::{norm_axis, split_at_axis};
use crate::tensor::{Float, Tensor};

/// Runs `f(line_in, line_out)` on every 1-D line along an axis, where lines are strided by `inner`.
fn for_lines<T: Float>(
    src: &[T],
    dst: &mut [T],
    outer: usize,
    len: usize,
    inner: usize,
    f: impl Fn(&[T], &mut [T]),
) {
    let mut a = vec![T::zero(); len];
    let mut b = vec![T::zero(); len];
    for o in 0..outer {
        for i in 0..inner {
            for k in 0..len {
                a[k] = src[(o * len + k) * inner + i];
            }
            f(&a, &mut b);
            for k in 0..len {
                dst[(o * len + k) * inner + i] = b[k];
            }
        }
    }
}

impl<T: Float> Tensor<T> {
    /// Cumulative sum along `axis`; `exclusive` starts from 0 (y_i = Σ_{j<i} x_j).
    pub fn cumsum(&self, axis: isize, exclusive: bool) -> Tensor<T> {
        let ax = norm_axis(axis, self.rank());
        let shape = self.shape().to_vec();
        let (outer, len, inner) = split_at_axis(&shape, ax);
        let mut out = vec![T::zero(); self.numel()];
        let fwd = move |x: &[T], y: &mut [T]| {
            let mut acc = T::zero();
            for k in 0..x.len() {
                if exclusive {
                    y[k] = acc;
                    acc += x[k];
                } else {
                    acc += x[k];
                    y[k] = acc;
                }
            }
        };
        for_lines(self.data(), &mut out, outer, len, inner, fwd);
        Tensor::from_op(
            out,
            shape.clone(),
            "cumsum",
            vec![self.clone()],
            move |g, _| {
                // reverse cumulative sum of g
                let mut gx = vec![T::zero(); g.numel()];
                for_lines(
                    g.data(),
                    &mut gx,
                    outer,
                    len,
                    inner,
                    |g: &[T], y: &mut [T]| {
                        let mut acc = T::zero();
                        for k in (0..g.len()).rev() {
                            if exclusive {
                                y[k] = acc;
                                acc += g[k];
                            } else {
                                acc += g[k];
                                y[k] = acc;
                            }
                        }
                    },
                );
                vec![Some(Tensor::from_vec(gx, &shape))]
            },
        )
    }

    /// Cumulative product along `axis`; `exclusive` starts from 1 (y_i = Π_{j<i} x_j).
    ///
    /// The backward rule is exact without division (so zeros in x are fine):
    /// inclusive: dx_j = P_{j-1} S_j with S_j = g_j + x_{j+1} S_{j+1};
    /// exclusive: dx_j = P_{j-1} S'_j with S'_j = g_{j+1} + x_{j+1} S'_{j+1}, where P is the exclusive product.
    pub fn cumprod(&self, axis: isize, exclusive: bool) -> Tensor<T> {
        let ax = norm_axis(axis, self.rank());
        let shape = self.shape().to_vec();
        let (outer, len, inner) = split_at_axis(&shape, ax);
        let mut out = vec![T::zero(); self.numel()];
        for_lines(
            self.data(),
            &mut out,
            outer,
            len,
            inner,
            move |x: &[T], y: &mut [T]| {
                let mut acc = T::one();
                for k in 0..x.len() {
                    if exclusive {
                        y[k] = acc;
                        acc *= x[k];
                    } else {
                        acc *= x[k];
                        y[k] = acc;
                    }
                }
            },
        );
        let x = self.clone();
        Tensor::from_op(
            out,
            shape.clone(),
            "cumprod",
            vec![self.clone()],
            move |g, _| {
                // interleave x and g into one line buffer: process each line with both
                let n = len;
                let mut gx = vec![T::zero(); g.numel()];
                let xd = x.data();
                let gd = g.data();
                let mut xl = vec![T::zero(); n];
                let mut gl = vec![T::zero(); n];
                for o in 0..outer {
                    for i in 0..inner {
                        for k in 0..n {
                            xl[k] = xd[(o * n + k) * inner + i];
                            gl[k] = gd[(o * n + k) * inner + i];
                        }
                        let mut s = T::zero(); // S_{j+1} (or S'_{j+1})
                        let mut res = vec![T::zero(); n];
                        for j in (0..n).rev() {
                            let nxt = if j + 1 < n { xl[j + 1] } else { T::zero() };
                            s = if exclusive {
                                if j + 1 < n {
                                    gl[j + 1] + nxt * s
                                } else {
                                    T::zero()
                                }
                            } else {
                                gl[j] + nxt * s
                            };
                            res[j] = s;
                        }
                        let mut p = T::one();
                        for j in 0..n {
                            gx[(o * n + j) * inner + i] = p * res[j];
                            p *= xl[j];
                        }
                    }
                }
                vec![Some(Tensor::from_vec(gx, &shape))]
            },
        )
    }
}
