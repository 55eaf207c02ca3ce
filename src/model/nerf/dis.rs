//! Double Importance Sampling (paper Eqs. 10–18; docs/decisions.md, "DIS"), all of it but the coarse density
//! query, which runs the shared NeRF MLP in `nerf/mod.rs` (`sample_depths`):
//!
//! - Eqs. 12–14, the voxel-proximity density ρ^v = 1 / (mean distance to the k nearest voxel positions + ε),
//!   with an exact k-nearest search over a uniform bucket grid (equal to brute force, which is kept for tests);
//! - Eqs. 15–16, the mixture of the two densities normalised per ray, w = α·ρ̂^m + β·ρ̂^v;
//! - Eqs. 17–18, inverse-CDF sampling of the importance depths (`docs/reference.md`, "DIS as released", for the
//!   bins and the degenerate-bin rule);
//! - `render_from`: the importance depths alone or their union with the uniform ones ([`importance_depths`]).

use crate::config::{NerfConfig, RenderFrom};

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

/// Inverse-CDF sampling (docs/reference.md, "DIS as released"): per ray, weights `w` over the `n`
/// sample depths `z` (bins [z_0 … z_{n−1}, z_{n−1}]), pdf = w / (Σ w + 1e−5), cdf = [0, cumsum]; `m` values
/// u ~ U[0, 1) given per ray in `u` (R·m, ray-major; linspace when None), idx = searchsorted(cdf, u, right), and
/// the depth interpolated linearly inside the bin (denominators below 1e−5 replaced by 1). Returned sorted per
/// ray.
pub fn inverse_cdf(z: &[f64], w: &[f64], n: usize, m: usize, u: Option<&[f64]>) -> Vec<f64> {
    let rays = z.len() / n;
    let mut out = Vec::with_capacity(rays * m);
    for r in 0..rays {
        let zr = &z[r * n..(r + 1) * n];
        let wr = &w[r * n..(r + 1) * n];
        let total: f64 = wr.iter().sum::<f64>() + 1e-5;
        let mut cdf = Vec::with_capacity(n + 1);
        cdf.push(0.0);
        for &x in wr {
            cdf.push(cdf.last().unwrap() + x / total);
        }
        let bins: Vec<f64> = zr
            .iter()
            .copied()
            .chain(std::iter::once(zr[n - 1]))
            .collect();
        let mut zs: Vec<f64> = (0..m)
            .map(|k| {
                let u = match u {
                    Some(u) => u[r * m + k],
                    None => k as f64 / (m.max(2) - 1) as f64,
                };
                let idx = cdf.partition_point(|&c| c <= u); // searchsorted right
                let below = idx.saturating_sub(1);
                let above = idx.min(n);
                let denom = cdf[above] - cdf[below];
                let denom = if denom < 1e-5 { 1.0 } else { denom };
                bins[below] + (u - cdf[below]) / denom * (bins[above] - bins[below])
            })
            .collect();
        zs.sort_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal));
        out.extend(zs);
    }
    out
}

/// DIS after the coarse pass: from the coarse ray density `rho_m` (R·S, no gradient) at the uniform depths
/// `z_u` (R·S), the voxel-proximity density of each sample (Eqs. 12–14) over `voxel_pts`, the mixture (Eqs.
/// 15–16), `n_importance` inverse-CDF depths (Eqs. 17–18; at the uniforms `u`, R·n_importance, linspace
/// without), and what
/// `render_from` asks for: those alone (`importance`) or merged with the uniform ones and sorted (`union`).
pub fn importance_depths(
    cfg: &NerfConfig,
    rho_m: &[f64],
    voxel_pts: &[[f64; 3]],
    rays: &[([f64; 3], [f64; 3])],
    z_u: &[f64],
    u: Option<&[f64]>,
) -> Vec<f64> {
    let (r, nu) = (rays.len(), cfg.n_uniform);
    let grid = BucketGrid::new(voxel_pts, 0.25);
    let rho_v: Vec<f64> = (0..r * nu)
        .map(|i| {
            let (o, d) = &rays[i / nu];
            let p = [0, 1, 2].map(|a| o[a] + z_u[i] * d[a]);
            1.0 / (grid.knn_mean_distance(&p, cfg.dis_knn) + PROXIMITY_EPS)
        })
        .collect();
    let w = mix_densities(rho_m, &rho_v, nu, cfg.dis_alpha, cfg.dis_beta);
    let zi = inverse_cdf(z_u, &w, nu, cfg.n_importance, u);
    match cfg.render_from {
        RenderFrom::Importance => zi,
        RenderFrom::Union => {
            let m = cfg.n_importance;
            let mut out = Vec::with_capacity(r * (nu + m));
            for ray in 0..r {
                let mut row: Vec<f64> = z_u[ray * nu..(ray + 1) * nu]
                    .iter()
                    .chain(&zi[ray * m..(ray + 1) * m])
                    .copied()
                    .collect();
                row.sort_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal));
                out.extend(row);
            }
            out
        }
    }
}
