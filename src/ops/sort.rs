//! Ops without gradient, for sampling and post-processing: sort / argsort, top-k and searchsorted.
//! All work along the last axis; ties keep the lower index first (stable), NaN sorts last.

use std::cmp::Ordering;

use crate::tensor::{Float, Tensor};

fn cmp_asc<T: Float>(a: T, b: T) -> Ordering {
    a.partial_cmp(&b)
        .unwrap_or_else(|| a.is_nan().cmp(&b.is_nan()))
}

impl<T: Float> Tensor<T> {
    /// Stable argsort of each row along the last axis (`descending` keeps ties in index order too).
    pub fn argsort(&self, descending: bool) -> Vec<usize> {
        let n = self.dim(-1);
        let mut out = Vec::with_capacity(self.numel());
        for row in self.data().chunks(n.max(1)) {
            let mut idx: Vec<usize> = (0..row.len()).collect();
            if descending {
                idx.sort_by(|&i, &j| {
                    let (a, b) = (row[i], row[j]);
                    match (a.is_nan(), b.is_nan()) {
                        (false, false) => b.partial_cmp(&a).unwrap(),
                        (x, y) => x.cmp(&y),
                    }
                });
            } else {
                idx.sort_by(|&i, &j| cmp_asc(row[i], row[j]));
            }
            out.extend(idx);
        }
        out
    }

    /// Sorted values along the last axis (no gradient).
    pub fn sort(&self, descending: bool) -> Tensor<T> {
        let n = self.dim(-1).max(1);
        let idx = self.argsort(descending);
        let d = self.data();
        let v: Vec<T> = idx
            .iter()
            .enumerate()
            .map(|(p, &i)| d[(p / n) * n + i])
            .collect();
        Tensor::from_vec(v, self.shape())
    }

    /// The `k` largest values of each row along the last axis and their indices, in descending order.
    pub fn topk(&self, k: usize) -> (Tensor<T>, Vec<usize>) {
        let n = self.dim(-1);
        assert!(k <= n, "topk: k = {k} exceeds the axis length {n}");
        let idx = self.argsort(true);
        let mut vals = Vec::new();
        let mut ids = Vec::new();
        for (r, row) in idx.chunks(n.max(1)).enumerate() {
            for &i in &row[..k] {
                ids.push(i);
                vals.push(self.data()[r * n + i]);
            }
        }
        let mut shape = self.shape().to_vec();
        *shape.last_mut().unwrap() = k;
        (Tensor::from_vec(vals, &shape), ids)
    }

    /// `torch.searchsorted` along the last axis: for each value, the insertion index into the sorted row of
    /// `self` (left: first i with row[i] >= v; right: first i with row[i] > v). `values` has the same leading
    /// dims as self (or self is 1-D and shared).
    pub fn searchsorted(&self, values: &Tensor<T>, right: bool) -> Vec<usize> {
        let n = self.dim(-1);
        let m = values.dim(-1);
        let rows_s = self.numel() / n.max(1);
        let rows_v = values.numel() / m.max(1);
        assert!(
            rows_s == 1 || rows_s == rows_v,
            "searchsorted: batch dims differ"
        );
        let mut out = Vec::with_capacity(values.numel());
        for r in 0..rows_v {
            let row = if rows_s == 1 {
                &self.data()[..n]
            } else {
                &self.data()[r * n..(r + 1) * n]
            };
            for &v in &values.data()[r * m..(r + 1) * m] {
                out.push(if right {
                    row.partition_point(|&x| x <= v)
                } else {
                    row.partition_point(|&x| x < v)
                });
            }
        }
        out
    }
}
