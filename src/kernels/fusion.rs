//! Multi-view voxel fusion kernels on channel-last feature maps (V, H, W, C), fused so the per-view volume
//! (V × C × voxels) is never materialised (docs/decisions.md, "Memory and time at paper scale"):
//!
//! - `ops::fusion::gather_mean`: nearest-pixel back-projection averaged over the valid views (NeRF-Det / ImVoxelNet);
//! - `ops::fusion::bilinear_max`: bilinear sampling at continuous points, channel-wise max over valid views, the winning
//!   view per channel (kept for backward), and per voxel the valid view whose sampled feature has the largest
//!   L2 norm (PEOM Eqs. 5–8).
//!
//! Raw-slice forward and backward passes; the graph ops are in `ops::fusion`. Backward passes are parallel over views: each view's gradient plane is written by one task, in voxel order,
//! so results are deterministic.

use rayon::prelude::*;

use crate::kernels::sample::{Corners, corners};
use crate::tensor::Float;

/// Per-voxel results of `ops::fusion::bilinear_max` that are not differentiable.
#[derive(Clone, Debug)]
pub struct MaxFusionInfo {
    /// Valid views per voxel.
    pub count: Vec<u32>,
    /// The valid view with the largest feature norm (ties: lowest index), or u32::MAX if none.
    pub best_view: Vec<u32>,
}

/// Forward of `ops::fusion::gather_mean` on raw slices: `feat` (V, H, W, C) of shape `(v, plane, c)`,
/// `pix[v * N + n]` the flat pixel index of voxel n in view v (or None) -> the mean (N, C) and the valid-view
/// count per voxel.
pub fn gather_mean_forward<T: Float>(
    fd: &[T],
    (v, plane, c): (usize, usize, usize),
    pix: &[Option<u32>],
    n: usize,
) -> (Vec<T>, Vec<u32>) {
    let count: Vec<u32> = (0..n)
        .map(|j| (0..v).filter(|&i| pix[i * n + j].is_some()).count() as u32)
        .collect();
    let mut out = vec![T::zero(); n * c];
    out.par_chunks_mut(c).enumerate().for_each(|(j, o)| {
        if count[j] == 0 {
            return;
        }
        for i in 0..v {
            if let Some(p) = pix[i * n + j] {
                let src = &fd[i * plane + p as usize * c..i * plane + (p as usize + 1) * c];
                o.iter_mut().zip(src).for_each(|(a, &b)| *a += b);
            }
        }
        let inv = T::one() / (T::from_f64(count[j] as f64) + T::from_f64(1e-8));
        o.iter_mut().for_each(|a| *a *= inv);
    });
    (out, count)
}

/// Backward of [`gather_mean_forward`]: the gradient `gd` (N, C) spread back to the views' pixels.
pub fn gather_mean_backward<T: Float>(
    gd: &[T],
    (v, plane, c): (usize, usize, usize),
    pix: &[Option<u32>],
    count: &[u32],
) -> Vec<T> {
    let n = count.len();
    let mut gf = vec![T::zero(); v * plane];
    gf.par_chunks_mut(plane).enumerate().for_each(|(i, gp)| {
        for j in 0..n {
            if let Some(p) = pix[i * n + j] {
                let inv = T::one() / (T::from_f64(count[j] as f64) + T::from_f64(1e-8));
                let dst = &mut gp[p as usize * c..(p as usize + 1) * c];
                dst.iter_mut()
                    .zip(&gd[j * c..(j + 1) * c])
                    .for_each(|(a, &b)| *a += b * inv);
            }
        }
    });
    gf
}

/// Shape of a channel-last stack of maps (V, H, W, C) and its points (V, N, 2), for the raw kernels.
#[derive(Clone, Copy, Debug)]
pub struct MapsShape {
    /// Views V.
    pub views: usize,
    /// Map height H.
    pub h: usize,
    /// Map width W.
    pub w: usize,
    /// Channels C.
    pub c: usize,
    /// Points per view N.
    pub n: usize,
}

impl MapsShape {
    /// Values per view map (H·W·C).
    pub fn plane(&self) -> usize {
        self.h * self.w * self.c
    }

    /// The stencil of point j in view i.
    fn stencil<T: Float>(&self, pts: &[T], i: usize, j: usize) -> Corners<T> {
        let q = 2 * (i * self.n + j);
        corners(pts[q], pts[q + 1], self.h, self.w)
    }
}

/// The gradients of a multi-view kernel, computed per view: `work(i, map_grad, point_grad)` fills view i's
/// map-gradient plane (H·W·C) and point gradients (2N) when asked for. One task per view writes only its own
/// planes, so the result does not depend on the thread count. Returns (maps' gradient, points' gradient),
/// empty where not wanted.
fn per_view_grads<T: Float>(
    s: MapsShape,
    (want_maps, want_pts): (bool, bool),
    work: impl Fn(usize, Option<&mut [T]>, Option<&mut [T]>) + Sync,
) -> (Vec<T>, Vec<T>) {
    let (plane, pv) = (s.plane().max(1), 2 * s.n.max(1));
    let mut gm = vec![T::zero(); if want_maps { s.views * s.plane() } else { 0 }];
    let mut gp = vec![T::zero(); if want_pts { s.views * s.n * 2 } else { 0 }];
    match (want_maps, want_pts) {
        (true, true) => gm
            .par_chunks_mut(plane)
            .zip(gp.par_chunks_mut(pv))
            .enumerate()
            .for_each(|(i, (m, p))| work(i, Some(m), Some(p))),
        (true, false) => gm
            .par_chunks_mut(plane)
            .enumerate()
            .for_each(|(i, m)| work(i, Some(m), None)),
        (false, true) => gp
            .par_chunks_mut(pv)
            .enumerate()
            .for_each(|(i, p)| work(i, None, Some(p))),
        (false, false) => {}
    }
    (gm, gp)
}

/// Forward of `ops::fusion::bilinear_max` on raw slices: the pooled features (N, C), the winning view per (voxel,
/// channel), and the per-voxel count and best view.
pub fn bilinear_max_forward<T: Float>(
    s: MapsShape,
    feat: &[T],
    pts: &[T],
    valid: &[bool],
) -> (Vec<T>, Vec<u16>, MaxFusionInfo) {
    let (n, c, plane) = (s.n, s.c, s.plane());
    let mut pooled = vec![T::zero(); n * c];
    let mut winner = vec![u16::MAX; n * c];
    let mut best_view = vec![u32::MAX; n];
    let mut count = vec![0u32; n];
    pooled
        .par_chunks_mut(c.max(1))
        .zip(winner.par_chunks_mut(c.max(1)))
        .zip(best_view.par_iter_mut().zip(count.par_iter_mut()))
        .enumerate()
        .for_each(|(j, ((po, wi), (bv, cnt)))| {
            let mut val = vec![T::zero(); c];
            let mut best_norm = T::neg_infinity();
            for i in (0..s.views).filter(|&i| valid[i * n + j]) {
                *cnt += 1;
                sample_into(&feat[i * plane..], &s.stencil(pts, i, j), &mut val);
                let norm = val.iter().fold(T::zero(), |a, &b| a + b * b);
                if norm > best_norm {
                    best_norm = norm;
                    *bv = i as u32;
                }
                for ch in 0..c {
                    if wi[ch] == u16::MAX || val[ch] > po[ch] {
                        po[ch] = val[ch];
                        wi[ch] = i as u16;
                    }
                }
            }
        });
    (pooled, winner, MaxFusionInfo { count, best_view })
}

/// Backward of `ops::fusion::bilinear_max` on raw slices: each channel's gradient `g` (N, C) flows to its winning view only.
pub fn bilinear_max_backward<T: Float>(
    s: MapsShape,
    feat: &[T],
    pts: &[T],
    winner: &[u16],
    g: &[T],
    want: (bool, bool),
) -> (Vec<T>, Vec<T>) {
    let (c, plane) = (s.c, s.plane());
    per_view_grads(s, want, |i, mut gfp, mut gpv| {
        for j in 0..s.n {
            if !winner[j * c..(j + 1) * c].contains(&(i as u16)) {
                continue;
            }
            let st = s.stencil(pts, i, j);
            let (mut dx, mut dy) = (T::zero(), T::zero());
            for ch in (0..c).filter(|&ch| winner[j * c + ch] as usize == i) {
                let gv = g[j * c + ch];
                for k in (0..4).filter(|k| st.valid >> k & 1 == 1) {
                    let idx = st.off[k] * c + ch;
                    if let Some(gf) = gfp.as_deref_mut() {
                        gf[idx] += st.w[k] * gv;
                    }
                    let f = feat[i * plane + idx] * gv;
                    dx += st.dwx[k] * f;
                    dy += st.dwy[k] * f;
                }
            }
            if let Some(gp) = gpv.as_deref_mut() {
                gp[2 * j] = dx;
                gp[2 * j + 1] = dy;
            }
        }
    })
}

/// The bilinear sample of one channel-last map plane at a stencil, written to `out` (C values).
fn sample_into<T: Float>(plane: &[T], s: &Corners<T>, out: &mut [T]) {
    let c = out.len();
    out.iter_mut().for_each(|x| *x = T::zero());
    for k in 0..4 {
        if s.valid >> k & 1 == 1 {
            let base = s.off[k] * c;
            let wk = s.w[k];
            out.iter_mut()
                .zip(&plane[base..base + c])
                .for_each(|(a, &b)| *a += wk * b);
        }
    }
}

/// The adjoint of [`sample_into`] for the output gradient `gf` (C values) of one sample at stencil `st` of the
/// channel-last `map`: adds w_k · gf to the map gradient `gmap` at each corner (when given), and returns the
/// point's gradient (d/dx, d/dy) = Σ_k (dw_k/dx, dw_k/dy) · ⟨map_k, gf⟩ (zero unless `want_point`).
fn sample_adjoint<T: Float>(
    st: &Corners<T>,
    map: &[T],
    gf: &[T],
    mut gmap: Option<&mut [T]>,
    want_point: bool,
) -> (T, T) {
    let c = gf.len();
    let (mut dx, mut dy) = (T::zero(), T::zero());
    for k in (0..4).filter(|k| st.valid >> k & 1 == 1) {
        let base = st.off[k] * c;
        if let Some(gm) = gmap.as_deref_mut() {
            let wk = st.w[k];
            gm[base..base + c]
                .iter_mut()
                .zip(gf)
                .for_each(|(a, &b)| *a += wk * b);
        }
        if want_point {
            let dot = map[base..base + c]
                .iter()
                .zip(gf)
                .fold(T::zero(), |a, (&x, &y)| a + x * y);
            dx += st.dwx[k] * dot;
            dy += st.dwy[k] * dot;
        }
    }
    (dx, dy)
}

/// ε of the masked mean and variance: both divide by (valid views + ε).
const MEAN_VAR_EPS: f64 = 1e-8;

/// Forward of `ops::fusion::bilinear_mean_var` on raw slices: (P, 2C) = [mean, var] per point and the valid-view counts.
pub fn bilinear_mean_var_forward<T: Float>(
    s: MapsShape,
    maps: &[T],
    pts: &[T],
    valid: &[bool],
) -> (Vec<T>, Vec<u32>) {
    let (n, c, plane) = (s.n, s.c, s.plane());
    let count: Vec<u32> = (0..n)
        .map(|j| (0..s.views).filter(|&i| valid[i * n + j]).count() as u32)
        .collect();
    let eps = T::from_f64(MEAN_VAR_EPS);
    let mut out = vec![T::zero(); n * 2 * c];
    out.par_chunks_mut((2 * c).max(1))
        .enumerate()
        .with_min_len(64)
        .for_each_init(Vec::new, |f: &mut Vec<T>, (j, o)| {
            if count[j] == 0 {
                return;
            }
            // each valid view's sample once, then the mean and the variance around it
            f.clear();
            f.resize(count[j] as usize * c, T::zero());
            let views = (0..s.views).filter(|&i| valid[i * n + j]);
            for (fv, i) in f.chunks_mut(c.max(1)).zip(views) {
                sample_into(&maps[i * plane..], &s.stencil(pts, i, j), fv);
            }
            let inv = T::one() / (T::from_f64(count[j] as f64) + eps);
            let (mean, var) = o.split_at_mut(c);
            for fv in f.chunks(c.max(1)) {
                mean.iter_mut().zip(fv).for_each(|(a, &b)| *a += b);
            }
            mean.iter_mut().for_each(|a| *a *= inv);
            for fv in f.chunks(c.max(1)) {
                var.iter_mut()
                    .zip(fv.iter().zip(mean.iter()))
                    .for_each(|(a, (&b, &m))| *a += (b - m) * (b - m));
            }
            var.iter_mut().for_each(|a| *a *= inv);
        });
    (out, count)
}

/// Backward of `ops::fusion::bilinear_mean_var` on raw slices, from the forward's output `out` (for the means) and counts:
/// the samples are recomputed, nothing per view was stored.
pub fn bilinear_mean_var_backward<T: Float>(
    s: MapsShape,
    maps: &[T],
    pts: &[T],
    valid: &[bool],
    (out, count): (&[T], &[u32]),
    g: &[T],
    want: (bool, bool),
) -> (Vec<T>, Vec<T>) {
    let (n, c, plane) = (s.n, s.c, s.plane());
    let eps = T::from_f64(MEAN_VAR_EPS);
    let two = T::from_f64(2.0);
    per_view_grads(s, want, |i, mut gmp, mut gpv| {
        let mut f = vec![T::zero(); c];
        let mut gf = vec![T::zero(); c];
        for j in (0..n).filter(|&j| valid[i * n + j]) {
            let inv = T::one() / (T::from_f64(count[j] as f64) + eps);
            let st = s.stencil(pts, i, j);
            sample_into(&maps[i * plane..], &st, &mut f);
            let m = &out[j * 2 * c..j * 2 * c + c];
            let (g_mean, g_var) = g[j * 2 * c..(j + 1) * 2 * c].split_at(c);
            // d/df_v: g_mean/D + g_var·(2/D)·(f_v − m − Σ_u(f_u − m)/D), Σ_u(f_u − m) = ε·m
            for ch in 0..c {
                gf[ch] =
                    g_mean[ch] * inv + g_var[ch] * two * inv * (f[ch] - m[ch] - eps * m[ch] * inv);
            }
            let map = &maps[i * plane..(i + 1) * plane];
            let (dx, dy) = sample_adjoint(&st, map, &gf, gmp.as_deref_mut(), gpv.is_some());
            if let Some(gp) = gpv.as_deref_mut() {
                gp[2 * j] = dx;
                gp[2 * j + 1] = dy;
            }
        }
    })
}

/// Forward of `ops::fusion::bilinear_pairs` on raw slices: row p of the result (P, C) is the bilinear sample of view
/// `pairs[p].0` at point `pts[pairs[p].0, pairs[p].1]`.
pub fn bilinear_pairs_forward<T: Float>(
    s: MapsShape,
    maps: &[T],
    pts: &[T],
    pairs: &[(u32, u32)],
) -> Vec<T> {
    let mut out = vec![T::zero(); pairs.len() * s.c];
    out.par_chunks_mut(s.c.max(1))
        .zip(pairs.par_iter())
        .with_min_len(256)
        .for_each(|(o, &(i, j))| {
            let (i, j) = (i as usize, j as usize);
            sample_into(&maps[i * s.plane()..], &s.stencil(pts, i, j), o);
        });
    out
}

/// Backward of `ops::fusion::bilinear_pairs` on raw slices, given the output gradient `g` (P, C); a point read through
/// several pairs of the same view gets the sum.
pub fn bilinear_pairs_backward<T: Float>(
    s: MapsShape,
    maps: &[T],
    pts: &[T],
    pairs: &[(u32, u32)],
    g: &[T],
    want: (bool, bool),
) -> (Vec<T>, Vec<T>) {
    let (c, plane) = (s.c, s.plane());
    let mut by_view = vec![Vec::new(); s.views];
    for (p, &(i, _)) in pairs.iter().enumerate() {
        by_view[i as usize].push(p);
    }
    per_view_grads(s, want, |i, mut gmp, mut gpv| {
        let fv = &maps[i * plane..(i + 1) * plane];
        for &p in &by_view[i] {
            let j = pairs[p].1 as usize;
            let st = s.stencil(pts, i, j);
            let gr = &g[p * c..(p + 1) * c];
            let (dx, dy) = sample_adjoint(&st, fv, gr, gmp.as_deref_mut(), gpv.is_some());
            if let Some(gp) = gpv.as_deref_mut() {
                gp[2 * j] += dx;
                gp[2 * j + 1] += dy;
            }
        }
    })
}
