//! Shape ops: reshape, permute/transpose, expand, concat/stack, narrow (slice) and constant padding.

use rayon::prelude::*;

use crate::ops::broadcast::sum_to_shape;
use crate::tensor::shape::{norm_axis, numel, split_at_axis, strides};
use crate::tensor::{Float, Tensor};

/// Side of the square blocks a batched transpose copies at a time (32 x 32 f32 = 4 KB read and written).
const TRANSPOSE_BLOCK: usize = 32;

/// When `perm` keeps the leading axes 0..b and rotates the rest (output axes j+1.., then b..=j), it is a
/// batch of 2D transposes: (rows, cols) = the products of shape[b..=j] and shape[j+1..], each rows x cols
/// matrix to cols x rows (`[0, 2, 1]` on (V, h, N), `[0, 2, 3, 1]` on (V, C, H, W)).
fn as_batched_transpose(shape: &[usize], perm: &[usize]) -> Option<(usize, usize)> {
    let b = perm
        .iter()
        .enumerate()
        .take_while(|&(i, &p)| i == p)
        .count();
    let rest = &perm[b..];
    let first = *rest.first()?;
    // rest = first, first + 1, ..., rank - 1, b, b + 1, ..., first - 1
    let rotated = rest
        .iter()
        .enumerate()
        .all(|(i, &p)| p == b + (first - b + i) % rest.len());
    (rotated && first > b).then(|| {
        let prod = |r: std::ops::Range<usize>| shape[r].iter().product::<usize>();
        (prod(b..first), prod(first..shape.len()))
    })
}

/// Transposes each row-major rows x cols matrix in `data` (one after the other), in square blocks so that
/// both the reads and the writes stay within a few cache lines per row.
fn batched_transpose<T: Float>(data: &[T], rows: usize, cols: usize) -> Vec<T> {
    let mut out = vec![T::zero(); data.len()];
    if out.is_empty() {
        return out;
    }
    let bs = TRANSPOSE_BLOCK;
    // per matrix, one task per strip of bs output rows (bs input columns); within it, bs x bs blocks
    out.par_chunks_mut(rows * cols)
        .zip(data.par_chunks(rows * cols))
        .for_each(|(o, x)| {
            o.par_chunks_mut(bs * rows)
                .enumerate()
                .for_each(|(ci, strip)| {
                    let (c0, w) = (ci * bs, strip.len() / rows);
                    for r0 in (0..rows).step_by(bs) {
                        for r in r0..(r0 + bs).min(rows) {
                            let src = &x[r * cols + c0..r * cols + c0 + w];
                            for (c, &v) in src.iter().enumerate() {
                                strip[c * rows + r] = v;
                            }
                        }
                    }
                });
        });
    out
}

/// Copies `data` (shape `shape`) into the axis order `perm` (output axis i = input axis perm[i]).
pub(crate) fn permute_raw<T: Float>(data: &[T], shape: &[usize], perm: &[usize]) -> Vec<T> {
    if let Some((rows, cols)) = as_batched_transpose(shape, perm) {
        return batched_transpose(data, rows, cols);
    }
    let st = strides(shape);
    let oshape: Vec<usize> = perm.iter().map(|&p| shape[p]).collect();
    let ost: Vec<usize> = perm.iter().map(|&p| st[p]).collect();
    let n = numel(shape);
    let mut out = vec![T::zero(); n];
    if n == 0 {
        return out;
    }
    // parallel over the first output axis; rows are independent
    let rank = oshape.len();
    let row = if rank > 0 { n / oshape[0].max(1) } else { 1 };
    if rank == 0 {
        out[0] = data[0];
        return out;
    }
    out.par_chunks_mut(row.max(1))
        .enumerate()
        .for_each(|(i0, o)| {
            let base = i0 * ost[0];
            crate::tensor::shape::for_each_strided(&oshape[1..], &ost[1..], |k, off| {
                o[k] = data[base + off]
            });
        });
    out
}

impl<T: Float> Tensor<T> {
    /// Same data, new shape (one dimension may be given as usize::MAX to infer it). Zero-copy.
    pub fn reshape(&self, shape: &[usize]) -> Tensor<T> {
        let mut s = shape.to_vec();
        if let Some(p) = s.iter().position(|&d| d == usize::MAX) {
            let known: usize = s.iter().filter(|&&d| d != usize::MAX).product();
            assert!(
                known > 0 && self.numel().is_multiple_of(known),
                "reshape: cannot infer {shape:?} from {:?}",
                self.shape()
            );
            s[p] = self.numel() / known;
        }
        assert_eq!(
            numel(&s),
            self.numel(),
            "reshape: {:?} -> {:?} changes the element count",
            self.shape(),
            s
        );
        if s == self.shape() {
            return self.clone();
        }
        let src_shape = self.shape().to_vec();
        Tensor::from_op_shared(
            self.data_arc(),
            s,
            "reshape",
            vec![self.clone()],
            move |g, _| {
                vec![Some(Tensor::from_op_shared(
                    g.data_arc(),
                    src_shape,
                    "reshape",
                    vec![],
                    |_, _| vec![],
                ))]
            },
        )
    }

    /// Flattens to 1-D.
    pub fn flatten(&self) -> Tensor<T> {
        self.reshape(&[self.numel()])
    }

    /// Inserts a size-1 axis at `axis`.
    pub fn unsqueeze(&self, axis: usize) -> Tensor<T> {
        let mut s = self.shape().to_vec();
        assert!(axis <= s.len(), "unsqueeze axis out of range");
        s.insert(axis, 1);
        self.reshape(&s)
    }

    /// Removes a size-1 axis.
    pub fn squeeze(&self, axis: isize) -> Tensor<T> {
        let ax = norm_axis(axis, self.rank());
        assert_eq!(self.shape()[ax], 1, "squeeze of a non-unit axis");
        let mut s = self.shape().to_vec();
        s.remove(ax);
        self.reshape(&s)
    }

    /// Reorders axes: output axis i is input axis `perm[i]`.
    pub fn permute(&self, perm: &[usize]) -> Tensor<T> {
        assert_eq!(perm.len(), self.rank(), "permute: wrong number of axes");
        let mut seen = vec![false; perm.len()];
        for &p in perm {
            assert!(
                p < perm.len() && !seen[p],
                "permute: {perm:?} is not a permutation"
            );
            seen[p] = true;
        }
        if perm.iter().enumerate().all(|(i, &p)| i == p) {
            return self.clone();
        }
        let oshape: Vec<usize> = perm.iter().map(|&p| self.shape()[p]).collect();
        let out = permute_raw(self.data(), self.shape(), perm);
        let mut inv = vec![0; perm.len()];
        for (i, &p) in perm.iter().enumerate() {
            inv[p] = i;
        }
        let os = oshape.clone();
        Tensor::from_op(out, oshape, "permute", vec![self.clone()], move |g, _| {
            let in_shape: Vec<usize> = inv.iter().map(|&i| os[i]).collect();
            vec![Some(Tensor::from_vec(
                permute_raw(g.data(), &os, &inv),
                &in_shape,
            ))]
        })
    }

    /// Swaps two axes.
    pub fn transpose(&self, a: isize, b: isize) -> Tensor<T> {
        let (a, b) = (norm_axis(a, self.rank()), norm_axis(b, self.rank()));
        let mut perm: Vec<usize> = (0..self.rank()).collect();
        perm.swap(a, b);
        self.permute(&perm)
    }

    /// Broadcasts to a larger shape (materialised); the gradient sums back.
    pub fn expand(&self, shape: &[usize]) -> Tensor<T> {
        let b = crate::tensor::shape::broadcast_shapes(self.shape(), shape);
        assert_eq!(
            b.as_deref(),
            Some(shape),
            "expand: {:?} does not broadcast to {shape:?}",
            self.shape()
        );
        if shape == self.shape() {
            return self.clone();
        }
        let out = crate::ops::broadcast::expand_raw(self.data(), self.shape(), shape);
        let (src, dst) = (self.shape().to_vec(), shape.to_vec());
        Tensor::from_op(
            out,
            shape.to_vec(),
            "expand",
            vec![self.clone()],
            move |g, _| {
                vec![Some(Tensor::from_vec(
                    sum_to_shape(g.data(), &dst, &src),
                    &src,
                ))]
            },
        )
    }

    /// Concatenates tensors along `axis`; all other dims must agree.
    pub fn concat(ts: &[Tensor<T>], axis: isize) -> Tensor<T> {
        assert!(!ts.is_empty(), "concat of nothing");
        let ax = norm_axis(axis, ts[0].rank());
        let base = ts[0].shape().to_vec();
        for t in ts {
            assert!(
                t.rank() == base.len()
                    && t.shape()
                        .iter()
                        .enumerate()
                        .all(|(i, &d)| i == ax || d == base[i]),
                "concat: shapes {:?} and {:?} differ off axis {ax}",
                base,
                t.shape()
            );
        }
        let lens: Vec<usize> = ts.iter().map(|t| t.shape()[ax]).collect();
        let total: usize = lens.iter().sum();
        let mut oshape = base.clone();
        oshape[ax] = total;
        let (outer, _, inner) = split_at_axis(&oshape, ax);
        let mut out = Vec::with_capacity(numel(&oshape));
        for o in 0..outer {
            for (t, &l) in ts.iter().zip(&lens) {
                out.extend_from_slice(&t.data()[o * l * inner..(o + 1) * l * inner]);
            }
        }
        let shapes: Vec<Vec<usize>> = ts.iter().map(|t| t.shape().to_vec()).collect();
        Tensor::from_op(out, oshape, "concat", ts.to_vec(), move |g, needs| {
            let mut offs = 0;
            let mut res = Vec::with_capacity(lens.len());
            for ((l, s), &need) in lens.iter().zip(&shapes).zip(needs) {
                if need {
                    let mut gd = Vec::with_capacity(numel(s));
                    for o in 0..outer {
                        let start = (o * total + offs) * inner;
                        gd.extend_from_slice(&g.data()[start..start + l * inner]);
                    }
                    res.push(Some(Tensor::from_vec(gd, s)));
                } else {
                    res.push(None);
                }
                offs += l;
            }
            res
        })
    }

    /// Stacks equal-shape tensors along a new axis.
    pub fn stack(ts: &[Tensor<T>], axis: usize) -> Tensor<T> {
        let us: Vec<Tensor<T>> = ts.iter().map(|t| t.unsqueeze(axis)).collect();
        Tensor::concat(&us, axis as isize)
    }

    /// The slice `start .. start + len` of `axis` (like `torch.narrow`).
    pub fn narrow(&self, axis: isize, start: usize, len: usize) -> Tensor<T> {
        let ax = norm_axis(axis, self.rank());
        let in_shape = self.shape().to_vec();
        assert!(
            start + len <= in_shape[ax],
            "narrow: {start}+{len} exceeds dim {} of {:?}",
            in_shape[ax],
            in_shape
        );
        let (outer, dlen, inner) = split_at_axis(&in_shape, ax);
        let mut out = Vec::with_capacity(outer * len * inner);
        for o in 0..outer {
            let s = (o * dlen + start) * inner;
            out.extend_from_slice(&self.data()[s..s + len * inner]);
        }
        let mut oshape = in_shape.clone();
        oshape[ax] = len;
        Tensor::from_op(out, oshape, "narrow", vec![self.clone()], move |g, _| {
            let mut gx = vec![T::zero(); numel(&in_shape)];
            for o in 0..outer {
                let s = (o * dlen + start) * inner;
                gx[s..s + len * inner]
                    .copy_from_slice(&g.data()[o * len * inner..(o + 1) * len * inner]);
            }
            vec![Some(Tensor::from_vec(gx, &in_shape))]
        })
    }

    /// Pads with a constant: `pads[i] = (before, after)` for each axis i.
    pub fn pad(&self, pads: &[(usize, usize)], value: f64) -> Tensor<T> {
        assert_eq!(pads.len(), self.rank(), "pad: one (before, after) per axis");
        let in_shape = self.shape().to_vec();
        let oshape: Vec<usize> = in_shape
            .iter()
            .zip(pads)
            .map(|(&d, &(a, b))| d + a + b)
            .collect();
        let ost = strides(&oshape);
        let offset: usize = pads.iter().zip(&ost).map(|(&(a, _), &s)| a * s).sum();
        let mut out = vec![T::from_f64(value); numel(&oshape)];
        // place input element at offset + sum(idx_i * ost_i)
        crate::tensor::shape::for_each_strided(&in_shape, &ost, |i, off| {
            out[offset + off] = self.data()[i]
        });
        Tensor::from_op(out, oshape, "pad", vec![self.clone()], move |g, _| {
            let mut gx = vec![T::zero(); numel(&in_shape)];
            crate::tensor::shape::for_each_strided(&in_shape, &ost, |i, off| {
                gx[i] = g.data()[offset + off]
            });
            vec![Some(Tensor::from_vec(gx, &in_shape))]
        })
    }
}
