//! Double Importance Sampling's voxel term (paper Eqs. 12-14, docs/decisions.md, "DIS" step 3): the voxel-proximity
//! density
//! ρ^v = 1 / (mean distance to the k nearest voxel positions + ε), with an exact k-nearest search over a
//! uniform bucket grid (equal to brute force, which is kept for tests), and the mixture of the two normalised
//! densities (step 4).

/// ε of ρ^v = 1 / (mean kNN distance + ε).
pub const PROXIMITY_EPS: f64 = 1e-6;

/// A uniform bucket grid over reference points for exact k-nearest-neighbour distances.
pub struct BucketGrid {
    pts: Vec<[f64; 3]>,
    lo: [f64; 3],
    cell: f64,
    dims: [usize; 3],
    start: Vec<usize>,
    order: Vec<usize>,
}

impl BucketGrid {
    /// Buckets `pts` with cells of about `cell` metres (at most 64 per axis).
    pub fn new(pts: &[[f64; 3]], cell: f64) -> Self {
        let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        for p in pts {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        if pts.is_empty() {
            lo = [0.0; 3];
            hi = [0.0; 3];
        }
        let span = (0..3).map(|a| hi[a] - lo[a]).fold(0.0f64, f64::max);
        let cell = cell.max(span / 64.0).max(1e-6);
        let dims = [0, 1, 2].map(|a| ((hi[a] - lo[a]) / cell).floor() as usize + 1);
        let idx = |p: &[f64; 3]| -> usize {
            let c = [0, 1, 2].map(|a| (((p[a] - lo[a]) / cell).floor() as usize).min(dims[a] - 1));
            (c[0] * dims[1] + c[1]) * dims[2] + c[2]
        };
        let ncell = dims[0] * dims[1] * dims[2];
        let mut count = vec![0usize; ncell + 1];
        for p in pts {
            count[idx(p) + 1] += 1;
        }
        for i in 0..ncell {
            count[i + 1] += count[i];
        }
        let start = count.clone();
        let mut fill = count;
        let mut order = vec![0; pts.len()];
        for (i, p) in pts.iter().enumerate() {
            let c = idx(p);
            order[fill[c]] = i;
            fill[c] += 1;
        }
        Self {
            pts: pts.to_vec(),
            lo,
            cell,
            dims,
            start,
            order,
        }
    }

    /// Mean distance from `q` to its `k` nearest reference points (all of them if fewer), exactly.
    pub fn knn_mean_distance(&self, q: &[f64; 3], k: usize) -> f64 {
        let k = k.min(self.pts.len());
        if k == 0 {
            return f64::INFINITY;
        }
        let qc = [0, 1, 2].map(|a| ((q[a] - self.lo[a]) / self.cell).floor() as i64);
        // Chebyshev distance (in cells) from the query's cell to the grid
        let to_grid = (0..3)
            .map(|a| {
                if qc[a] < 0 {
                    -qc[a]
                } else {
                    (qc[a] - (self.dims[a] as i64 - 1)).max(0)
                }
            })
            .max()
            .unwrap();
        let max_r = to_grid + self.dims.iter().max().copied().unwrap() as i64;
        let mut best: Vec<f64> = Vec::with_capacity(k + 1); // sorted ascending, at most k
        let dims = self.dims.map(|d| d as i64);
        for r in to_grid..=max_r {
            // the shell of cells at Chebyshev distance r from the query's cell, clipped to the grid
            let range = |a: usize| ((qc[a] - r).max(0), (qc[a] + r).min(dims[a] - 1));
            let ((x0, x1), (y0, y1), (z0, z1)) = (range(0), range(1), range(2));
            for cx in x0..=x1 {
                for cy in y0..=y1 {
                    let edge = (cx - qc[0]).abs().max((cy - qc[1]).abs()) == r;
                    let zs: Vec<i64> = if edge {
                        (z0..=z1).collect()
                    } else {
                        [qc[2] - r, qc[2] + r]
                            .into_iter()
                            .filter(|&z| z >= z0 && z <= z1)
                            .collect()
                    };
                    for cz in zs {
                        let ci =
                            (cx as usize * self.dims[1] + cy as usize) * self.dims[2] + cz as usize;
                        for &pi in &self.order[self.start[ci]..self.start[ci + 1]] {
                            let p = &self.pts[pi];
                            let d = ((p[0] - q[0]).powi(2)
                                + (p[1] - q[1]).powi(2)
                                + (p[2] - q[2]).powi(2))
                            .sqrt();
                            if best.len() < k || d < best[k - 1] {
                                let at = best.partition_point(|&b| b <= d);
                                best.insert(at, d);
                                best.truncate(k);
                            }
                        }
                    }
                }
            }
            // every point not yet seen lies in a cell beyond the shell: at least r cells away
            if best.len() == k && best[k - 1] <= r as f64 * self.cell {
                break;
            }
        }
        best.iter().sum::<f64>() / k as f64
    }
}

/// Brute-force reference of [`BucketGrid::knn_mean_distance`].
pub fn knn_mean_distance_brute(pts: &[[f64; 3]], q: &[f64; 3], k: usize) -> f64 {
    let mut d: Vec<f64> = pts
        .iter()
        .map(|p| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt())
        .collect();
    d.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let k = k.min(d.len());
    d[..k].iter().sum::<f64>() / k as f64
}

/// Eq. 15-16 with docs/decisions.md, "DIS" step 4: per ray (rows of `n`), ρ̂ = ρ / (Σ ρ + ε) for both densities and
/// w = α ρ̂^m + β ρ̂^v.
pub fn mix_densities(
    ray_density: &[f64],
    voxel_density: &[f64],
    n: usize,
    alpha: f64,
    beta: f64,
) -> Vec<f64> {
    let mut w = vec![0.0; ray_density.len()];
    for (r, out) in w.chunks_mut(n).enumerate() {
        let m = &ray_density[r * n..(r + 1) * n];
        let v = &voxel_density[r * n..(r + 1) * n];
        let (sm, sv) = (m.iter().sum::<f64>() + 1e-5, v.iter().sum::<f64>() + 1e-5);
        for j in 0..n {
            out[j] = alpha * m[j] / sm + beta * v[j] / sv;
        }
    }
    w
}
