//! Indexing ops: index_select, gather and scatter_add along an axis (PyTorch semantics).

use crate::tensor::shape::{norm_axis, numel, split_at_axis};
use crate::tensor::{Float, Tensor};

/// out[o, j, i] = src[o, idx[o, j, i], i] for index shape (outer, jlen, inner) against src (outer, len, inner).
fn gather_raw<T: Float>(
    src: &[T],
    len: usize,
    idx: &[usize],
    outer: usize,
    jlen: usize,
    inner: usize,
) -> Vec<T> {
    let mut out = vec![T::zero(); idx.len()];
    for o in 0..outer {
        for j in 0..jlen {
            for i in 0..inner {
                let p = (o * jlen + j) * inner + i;
                let k = idx[p];
                assert!(k < len, "gather index {k} out of range {len}");
                out[p] = src[(o * len + k) * inner + i];
            }
        }
    }
    out
}

/// dst[o, idx[o, j, i], i] += src[o, j, i].
fn scatter_add_raw<T: Float>(
    dst: &mut [T],
    len: usize,
    idx: &[usize],
    src: &[T],
    outer: usize,
    jlen: usize,
    inner: usize,
) {
    for o in 0..outer {
        for j in 0..jlen {
            for i in 0..inner {
                let p = (o * jlen + j) * inner + i;
                let k = idx[p];
                assert!(k < len, "scatter index {k} out of range {len}");
                dst[(o * len + k) * inner + i] += src[p];
            }
        }
    }
}

fn check_index_shape(t: &[usize], idx_shape: &[usize], ax: usize, what: &str) {
    assert_eq!(
        t.len(),
        idx_shape.len(),
        "{what}: index rank differs from tensor rank"
    );
    for (d, (&a, &b)) in t.iter().zip(idx_shape).enumerate() {
        assert!(
            d == ax || a == b,
            "{what}: index shape {idx_shape:?} must match {t:?} off axis {ax}"
        );
    }
}

impl<T: Float> Tensor<T> {
    /// Selects entries `idx` along `axis` (the output has `idx.len()` there); gradient by scatter-add.
    pub fn index_select(&self, axis: isize, idx: &[usize]) -> Tensor<T> {
        let ax = norm_axis(axis, self.rank());
        let in_shape = self.shape().to_vec();
        let (outer, len, inner) = split_at_axis(&in_shape, ax);
        let mut out = Vec::with_capacity(outer * idx.len() * inner);
        for o in 0..outer {
            for &k in idx {
                assert!(k < len, "index_select: index {k} out of range {len}");
                out.extend_from_slice(
                    &self.data()[(o * len + k) * inner..(o * len + k + 1) * inner],
                );
            }
        }
        let mut oshape = in_shape.clone();
        oshape[ax] = idx.len();
        let idx = idx.to_vec();
        Tensor::from_op(
            out,
            oshape,
            "index_select",
            vec![self.clone()],
            move |g, _| {
                let mut gx = vec![T::zero(); numel(&in_shape)];
                let n = idx.len();
                for o in 0..outer {
                    for (j, &k) in idx.iter().enumerate() {
                        let dst = &mut gx[(o * len + k) * inner..(o * len + k + 1) * inner];
                        let src = &g.data()[(o * n + j) * inner..(o * n + j + 1) * inner];
                        dst.iter_mut().zip(src).for_each(|(d, &s)| *d += s);
                    }
                }
                vec![Some(Tensor::from_vec(gx, &in_shape))]
            },
        )
    }

    /// `torch.gather`: out[.., j, ..] = self[.., idx[.., j, ..], ..] along `axis`; `idx` has shape `idx_shape`,
    /// equal to self's shape except along `axis`.
    pub fn gather(&self, axis: isize, idx: &[usize], idx_shape: &[usize]) -> Tensor<T> {
        let ax = norm_axis(axis, self.rank());
        check_index_shape(self.shape(), idx_shape, ax, "gather");
        assert_eq!(idx.len(), numel(idx_shape));
        let in_shape = self.shape().to_vec();
        let (outer, len, inner) = split_at_axis(&in_shape, ax);
        let jlen = idx_shape[ax];
        let out = gather_raw(self.data(), len, idx, outer, jlen, inner);
        let idx = idx.to_vec();
        Tensor::from_op(
            out,
            idx_shape.to_vec(),
            "gather",
            vec![self.clone()],
            move |g, _| {
                let mut gx = vec![T::zero(); numel(&in_shape)];
                scatter_add_raw(&mut gx, len, &idx, g.data(), outer, jlen, inner);
                vec![Some(Tensor::from_vec(gx, &in_shape))]
            },
        )
    }

    /// `torch.scatter_add`: a copy of self with `src[.., j, ..]` added at `self[.., idx[.., j, ..], ..]`.
    /// Gradients flow to self (identity) and to src (gather).
    pub fn scatter_add(&self, axis: isize, idx: &[usize], src: &Tensor<T>) -> Tensor<T> {
        let ax = norm_axis(axis, self.rank());
        check_index_shape(self.shape(), src.shape(), ax, "scatter_add");
        assert_eq!(
            idx.len(),
            src.numel(),
            "scatter_add: index and src sizes differ"
        );
        let (outer, len, inner) = split_at_axis(self.shape(), ax);
        let jlen = src.shape()[ax];
        let mut out = self.to_vec();
        scatter_add_raw(&mut out, len, idx, src.data(), outer, jlen, inner);
        let idx = idx.to_vec();
        let src_shape = src.shape().to_vec();
        Tensor::from_op(
            out,
            self.shape().to_vec(),
            "scatter_add",
            vec![self.clone(), src.clone()],
            move |g, needs| {
                vec![
                    needs[0].then(|| g.clone()),
                    needs[1].then(|| {
                        Tensor::from_vec(
                            gather_raw(g.data(), len, &idx, outer, jlen, inner),
                            &src_shape,
                        )
                    }),
                ]
            },
        )
    }
}
