//! Multi-view voxel fusion kernels on channel-last feature maps (V, H, W, C), fused so the per-view volume
//! (V × C × voxels) is never materialised (docs/decisions.md, "Memory and time at paper scale"):
//!
//! - [`gather_mean`]: nearest-pixel back-projection averaged over the valid views (NeRF-Det / ImVoxelNet);
//! - [`bilinear_max`]: bilinear sampling at continuous points, channel-wise max over valid views, the winning
//!   view per channel (kept for backward), and per voxel the valid view whose sampled feature has the largest
//!   L2 norm (PEOM Eqs. 5–8).
//!
//! Backward passes are parallel over views: each view's gradient plane is written by one task, in voxel order,
//! so results are deterministic.

use rayon::prelude::*;

use crate::tensor::{Float, Tensor};

/// Per-voxel results of [`bilinear_max`] that are not differentiable.
#[derive(Clone, Debug)]
pub struct MaxFusionInfo {
    /// Valid views per voxel.
    pub count: Vec<u32>,
    /// The valid view with the largest feature norm (ties: lowest index), or u32::MAX if none.
    pub best_view: Vec<u32>,
}

/// Mean over valid views of the nearest-pixel features: `feat` (V, H, W, C), `pix[v * N + n]` the flat pixel
/// index h·W + w of voxel n in view v (or None) -> (N, C), zero where no view is valid.
pub fn gather_mean<T: Float>(feat: &Tensor<T>, pix: &[Option<u32>], n: usize) -> Tensor<T> {
    assert_eq!(feat.rank(), 4, "gather_mean: features must be (V, H, W, C)");
    let (v, h, w, c) = (feat.dim(0), feat.dim(1), feat.dim(2), feat.dim(3));
    assert_eq!(pix.len(), v * n, "gather_mean: index size");
    let plane = h * w * c;
    let count: Vec<u32> = (0..n)
        .map(|j| (0..v).filter(|&i| pix[i * n + j].is_some()).count() as u32)
        .collect();
    let fd = feat.data();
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
    let pix = pix.to_vec();
    let fshape = feat.shape().to_vec();
    Tensor::from_op(
        out,
        vec![n, c],
        "gather_mean",
        vec![feat.clone()],
        move |g, _| {
            let gd = g.data();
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
            vec![Some(Tensor::from_vec(gf, &fshape))]
        },
    )
}

#[derive(Clone, Copy)]
struct Corners<T> {
    off: [usize; 4],
    w: [T; 4],
    dwx: [T; 4],
    dwy: [T; 4],
    valid: u8,
}

fn corners<T: Float>(x: T, y: T, h: usize, w: usize) -> Corners<T> {
    let (fx, fy) = (x.floor(), y.floor());
    let (ax, ay) = (x - fx, y - fy);
    let (x0, y0) = (fx.as_f64() as i64, fy.as_f64() as i64);
    let mut c = Corners {
        off: [0; 4],
        w: [T::zero(); 4],
        dwx: [T::zero(); 4],
        dwy: [T::zero(); 4],
        valid: 0,
    };
    let one = T::one();
    for k in 0..4 {
        let (bx, by) = ((k & 1) as i64, (k >> 1) as i64);
        let (xi, yi) = (x0 + bx, y0 + by);
        if xi < 0 || yi < 0 || xi >= w as i64 || yi >= h as i64 {
            continue;
        }
        let wx = if bx == 1 { ax } else { one - ax };
        let wy = if by == 1 { ay } else { one - ay };
        c.valid |= 1 << k;
        c.off[k] = yi as usize * w + xi as usize;
        c.w[k] = wx * wy;
        c.dwx[k] = if bx == 1 { wy } else { -wy };
        c.dwy[k] = if by == 1 { wx } else { -wx };
    }
    c
}

/// Bilinear sampling of `feat` (V, H, W, C) at `pts` (V, N, 2) pixel coordinates (x, y), max over the views
/// with `valid[v * N + n]` -> pooled (N, C) (0 where no view is valid), differentiable in the features and the
/// points; plus the per-voxel count and best view by feature norm.
pub fn bilinear_max<T: Float>(
    feat: &Tensor<T>,
    pts: &Tensor<T>,
    valid: &[bool],
) -> (Tensor<T>, MaxFusionInfo) {
    assert_eq!(
        feat.rank(),
        4,
        "bilinear_max: features must be (V, H, W, C)"
    );
    let (v, h, w, c) = (feat.dim(0), feat.dim(1), feat.dim(2), feat.dim(3));
    assert!(
        pts.rank() == 3 && pts.dim(0) == v && pts.dim(2) == 2,
        "bilinear_max: points must be (V, N, 2)"
    );
    let n = pts.dim(1);
    assert_eq!(valid.len(), v * n);
    let plane = h * w * c;
    let pd = pts.data();
    let fd = feat.data();
    // the stencil of pair (view i, voxel j), recomputed in backward rather than stored
    let stencil = move |pd: &[T], i: usize, j: usize| {
        let q = 2 * (i * n + j);
        corners(pd[q], pd[q + 1], h, w)
    };
    let mut pooled = vec![T::zero(); n * c];
    let mut winner = vec![u16::MAX; n * c];
    let mut best_view = vec![u32::MAX; n];
    let mut count = vec![0u32; n];
    pooled
        .par_chunks_mut(c)
        .zip(winner.par_chunks_mut(c))
        .zip(best_view.par_iter_mut().zip(count.par_iter_mut()))
        .enumerate()
        .for_each(|(j, ((po, wi), (bv, cnt)))| {
            let mut val = vec![T::zero(); c];
            let mut best_norm = T::neg_infinity();
            for i in 0..v {
                if !valid[i * n + j] {
                    continue;
                }
                *cnt += 1;
                let s = &stencil(pd, i, j);
                val.iter_mut().for_each(|x| *x = T::zero());
                for k in 0..4 {
                    if s.valid >> k & 1 == 1 {
                        let base = i * plane + s.off[k] * c;
                        let src = &fd[base..base + c];
                        let wk = s.w[k];
                        val.iter_mut().zip(src).for_each(|(a, &b)| *a += wk * b);
                    }
                }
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
    let fshape = feat.shape().to_vec();
    let pshape = pts.shape().to_vec();
    let (f2, p2) = (feat.clone(), pts.clone());
    let out = Tensor::from_op(
        pooled,
        vec![n, c],
        "bilinear_max",
        vec![feat.clone(), pts.clone()],
        move |g, needs| {
            let (gd, fd, pd) = (g.data(), f2.data(), p2.data());
            let mut gf = if needs[0] {
                vec![T::zero(); v * plane]
            } else {
                Vec::new()
            };
            let mut gp = vec![T::zero(); v * n * 2];
            let work = |i: usize, gfp: Option<&mut [T]>, gpv: &mut [T]| {
                let mut gfp = gfp;
                for j in 0..n {
                    let s = &stencil(pd, i, j);
                    let (mut dx, mut dy) = (T::zero(), T::zero());
                    for ch in 0..c {
                        if winner[j * c + ch] as usize != i {
                            continue;
                        }
                        let gv = gd[j * c + ch];
                        for k in 0..4 {
                            if s.valid >> k & 1 == 1 {
                                let idx = s.off[k] * c + ch;
                                if let Some(gf) = gfp.as_deref_mut() {
                                    gf[idx] += s.w[k] * gv;
                                }
                                let f = fd[i * plane + idx] * gv;
                                dx += s.dwx[k] * f;
                                dy += s.dwy[k] * f;
                            }
                        }
                    }
                    gpv[2 * j] = dx;
                    gpv[2 * j + 1] = dy;
                }
            };
            if needs[0] {
                gf.par_chunks_mut(plane)
                    .zip(gp.par_chunks_mut(2 * n))
                    .enumerate()
                    .for_each(|(i, (gfp, gpv))| work(i, Some(gfp), gpv));
            } else {
                gp.par_chunks_mut(2 * n)
                    .enumerate()
                    .for_each(|(i, gpv)| work(i, None, gpv));
            }
            vec![
                needs[0].then(|| Tensor::from_vec(gf, &fshape)),
                needs[1].then(|| Tensor::from_vec(gp, &pshape)),
            ]
        },
    );
    (out, MaxFusionInfo { count, best_view })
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

/// Bilinear sampling of `maps` (V, H, W, C) at `pts` (V, P, 2) pixel coordinates, then per point the masked
/// mean and variance over the views with `valid[v * P + p]` (docs/decisions.md, "NeRF branch"; docs/reference.md,
/// "Voxel opacity", "NeRF rendering"):
/// mean = Σ f_v / (n + 1e-8), var = Σ (f_v − mean)² / (n + 1e-8), both over the n valid views only. Returns
/// (P, 2C) = [mean, var] (zeros where no view is valid) and the valid-view count per point. Differentiable in
/// the maps and the points; nothing per view is stored: backward recomputes the samples.
pub fn bilinear_mean_var<T: Float>(
    maps: &Tensor<T>,
    pts: &Tensor<T>,
    valid: &[bool],
) -> (Tensor<T>, Vec<u32>) {
    assert_eq!(
        maps.rank(),
        4,
        "bilinear_mean_var: maps must be (V, H, W, C)"
    );
    let (v, h, w, c) = (maps.dim(0), maps.dim(1), maps.dim(2), maps.dim(3));
    assert!(
        pts.rank() == 3 && pts.dim(0) == v && pts.dim(2) == 2,
        "bilinear_mean_var: points must be (V, P, 2)"
    );
    let n = pts.dim(1);
    assert_eq!(valid.len(), v * n);
    let plane = h * w * c;
    // the stencil of pair (view i, point j), recomputed where needed rather than stored (V·P of them)
    let stencil = move |pd: &[T], i: usize, j: usize| {
        let q = 2 * (i * n + j);
        corners(pd[q], pd[q + 1], h, w)
    };
    let count: Vec<u32> = (0..n)
        .map(|j| (0..v).filter(|&i| valid[i * n + j]).count() as u32)
        .collect();
    let eps = T::from_f64(1e-8);
    let (fd, pd) = (maps.data(), pts.data());
    let mut out = vec![T::zero(); n * 2 * c];
    out.par_chunks_mut(2 * c)
        .enumerate()
        .with_min_len(64)
        .for_each_init(Vec::new, |f: &mut Vec<T>, (j, o)| {
            if count[j] == 0 {
                return;
            }
            // each valid view's sample once, then the mean and the variance around it
            f.clear();
            f.resize(count[j] as usize * c, T::zero());
            for (fv, i) in f.chunks_mut(c).zip((0..v).filter(|&i| valid[i * n + j])) {
                sample_into(&fd[i * plane..], &stencil(pd, i, j), fv);
            }
            let inv = T::one() / (T::from_f64(count[j] as f64) + eps);
            let (mean, var) = o.split_at_mut(c);
            for fv in f.chunks(c) {
                mean.iter_mut().zip(fv).for_each(|(a, &b)| *a += b);
            }
            mean.iter_mut().for_each(|a| *a *= inv);
            for fv in f.chunks(c) {
                var.iter_mut()
                    .zip(fv.iter().zip(mean.iter()))
                    .for_each(|(a, (&b, &m))| *a += (b - m) * (b - m));
            }
            var.iter_mut().for_each(|a| *a *= inv);
        });
    let (mshape, pshape) = (maps.shape().to_vec(), pts.shape().to_vec());
    let (m2, p2, valid) = (maps.clone(), pts.clone(), valid.to_vec());
    let mean_of: Vec<T> = out.chunks(2 * c).flat_map(|o| o[..c].to_vec()).collect();
    let cnt = count.clone();
    let res = Tensor::from_op(
        out,
        vec![n, 2 * c],
        "bilinear_mean_var",
        vec![maps.clone(), pts.clone()],
        move |g, needs| {
            let (gd, fd, pd) = (g.data(), m2.data(), p2.data());
            let two = T::from_f64(2.0);
            // view i's contribution: its map gradient plane and / or its points' gradients
            let work = |i: usize, mut gmp: Option<&mut [T]>, mut gpv: Option<&mut [T]>| {
                let mut f = vec![T::zero(); c];
                let mut gf = vec![T::zero(); c];
                for j in (0..n).filter(|&j| valid[i * n + j]) {
                    let inv = T::one() / (T::from_f64(cnt[j] as f64) + eps);
                    let s = stencil(pd, i, j);
                    sample_into(&fd[i * plane..], &s, &mut f);
                    let m = &mean_of[j * c..(j + 1) * c];
                    let (g_mean, g_var) = gd[j * 2 * c..(j + 1) * 2 * c].split_at(c);
                    // d/df_v: g_mean/D + g_var·(2/D)·(f_v − m − Σ_u(f_u − m)/D), Σ_u(f_u − m) = ε·m
                    for ch in 0..c {
                        gf[ch] = g_mean[ch] * inv
                            + g_var[ch] * two * inv * (f[ch] - m[ch] - eps * m[ch] * inv);
                    }
                    let (mut dx, mut dy) = (T::zero(), T::zero());
                    for k in (0..4).filter(|k| s.valid >> k & 1 == 1) {
                        let base = s.off[k] * c;
                        if let Some(gmp) = gmp.as_deref_mut() {
                            let wk = s.w[k];
                            gmp[base..base + c]
                                .iter_mut()
                                .zip(&gf)
                                .for_each(|(a, &b)| *a += wk * b);
                        }
                        if gpv.is_some() {
                            let src = &fd[i * plane + base..i * plane + base + c];
                            let dot = src.iter().zip(&gf).fold(T::zero(), |a, (&x, &y)| a + x * y);
                            dx += s.dwx[k] * dot;
                            dy += s.dwy[k] * dot;
                        }
                    }
                    if let Some(gpv) = gpv.as_deref_mut() {
                        gpv[2 * j] = dx;
                        gpv[2 * j + 1] = dy;
                    }
                }
            };
            let mut gm = vec![T::zero(); if needs[0] { v * plane } else { 0 }];
            let mut gp = vec![T::zero(); if needs[1] { v * n * 2 } else { 0 }];
            match (needs[0], needs[1]) {
                (true, true) => gm
                    .par_chunks_mut(plane)
                    .zip(gp.par_chunks_mut(2 * n))
                    .enumerate()
                    .for_each(|(i, (gmp, gpv))| work(i, Some(gmp), Some(gpv))),
                (true, false) => gm
                    .par_chunks_mut(plane)
                    .enumerate()
                    .for_each(|(i, gmp)| work(i, Some(gmp), None)),
                (false, true) => gp
                    .par_chunks_mut(2 * n)
                    .enumerate()
                    .for_each(|(i, gpv)| work(i, None, Some(gpv))),
                (false, false) => {}
            }
            vec![
                needs[0].then(|| Tensor::from_vec(gm, &mshape)),
                needs[1].then(|| Tensor::from_vec(gp, &pshape)),
            ]
        },
    );
    (res, count)
}

/// Shape of a channel-last stack of maps (V, H, W, C) and its points (V, N, 2), for the raw pair kernels.
#[derive(Clone, Copy, Debug)]
pub struct PairShape {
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

impl PairShape {
    fn plane(&self) -> usize {
        self.h * self.w * self.c
    }

    fn stencil<T: Float>(&self, pts: &[T], (i, j): (u32, u32)) -> Corners<T> {
        let q = 2 * (i as usize * self.n + j as usize);
        corners(pts[q], pts[q + 1], self.h, self.w)
    }
}

/// Forward of [`bilinear_pairs`] on raw slices: row p of `out` (P, C) is the bilinear sample of view
/// `pairs[p].0` at point `pts[pairs[p].0, pairs[p].1]`.
pub fn bilinear_pairs_forward<T: Float>(
    s: PairShape,
    maps: &[T],
    pts: &[T],
    pairs: &[(u32, u32)],
) -> Vec<T> {
    let mut out = vec![T::zero(); pairs.len() * s.c];
    out.par_chunks_mut(s.c.max(1))
        .zip(pairs.par_iter())
        .with_min_len(256)
        .for_each(|(o, &pair)| {
            let plane = &maps[pair.0 as usize * s.plane()..];
            sample_into(plane, &s.stencil(pts, pair), o);
        });
    out
}

/// Backward of [`bilinear_pairs`] on raw slices, given the output gradient `g` (P, C): the maps' gradient
/// (V, H, W, C) if `want_maps` and the points' gradient (V, N, 2) if `want_pts` (empty vectors otherwise).
/// Parallel over views; each view's planes are written by one task in pair order, so the result does not depend
/// on the thread count.
pub fn bilinear_pairs_backward<T: Float>(
    s: PairShape,
    maps: &[T],
    pts: &[T],
    pairs: &[(u32, u32)],
    g: &[T],
    (want_maps, want_pts): (bool, bool),
) -> (Vec<T>, Vec<T>) {
    let (c, plane) = (s.c, s.plane());
    let mut by_view = vec![Vec::new(); s.views];
    for (p, &(i, _)) in pairs.iter().enumerate() {
        by_view[i as usize].push(p);
    }
    let mut gm = vec![T::zero(); if want_maps { s.views * plane } else { 0 }];
    let mut gp = vec![T::zero(); if want_pts { s.views * s.n * 2 } else { 0 }];
    let work = |i: usize, mut gmp: Option<&mut [T]>, mut gpv: Option<&mut [T]>| {
        let fv = &maps[i * plane..(i + 1) * plane];
        for &p in &by_view[i] {
            let st = s.stencil(pts, pairs[p]);
            let gr = &g[p * c..(p + 1) * c];
            let (mut dx, mut dy) = (T::zero(), T::zero());
            for k in (0..4).filter(|k| st.valid >> k & 1 == 1) {
                let base = st.off[k] * c;
                if let Some(gmp) = gmp.as_deref_mut() {
                    let wk = st.w[k];
                    gmp[base..base + c]
                        .iter_mut()
                        .zip(gr)
                        .for_each(|(a, &b)| *a += wk * b);
                }
                if gpv.is_some() {
                    let dot = fv[base..base + c]
                        .iter()
                        .zip(gr)
                        .fold(T::zero(), |a, (&x, &y)| a + x * y);
                    dx += st.dwx[k] * dot;
                    dy += st.dwy[k] * dot;
                }
            }
            if let Some(gpv) = gpv.as_deref_mut() {
                let j = pairs[p].1 as usize;
                gpv[2 * j] += dx;
                gpv[2 * j + 1] += dy;
            }
        }
    };
    match (want_maps, want_pts) {
        (true, true) => gm
            .par_chunks_mut(plane.max(1))
            .zip(gp.par_chunks_mut(2 * s.n.max(1)))
            .enumerate()
            .for_each(|(i, (gmp, gpv))| work(i, Some(gmp), Some(gpv))),
        (true, false) => gm
            .par_chunks_mut(plane.max(1))
            .enumerate()
            .for_each(|(i, gmp)| work(i, Some(gmp), None)),
        (false, true) => gp
            .par_chunks_mut(2 * s.n.max(1))
            .enumerate()
            .for_each(|(i, gpv)| work(i, None, Some(gpv))),
        (false, false) => {}
    }
    (gm, gp)
}

/// Bilinear samples of `maps` (V, H, W, C) at chosen (view, point) pairs only: row p of the result (P, C) reads
/// view `pairs[p].0` at `pts[pairs[p].0, pairs[p].1]` (`pts` (V, N, 2) pixel coordinates (x, y), zero padding).
/// Differentiable in the maps and the points. OOM's per-view features of each voxel's K nearest views
/// (paper Eqs. 19–22) use it instead of sampling every view at every voxel.
pub fn bilinear_pairs<T: Float>(
    maps: &Tensor<T>,
    pts: &Tensor<T>,
    pairs: &[(u32, u32)],
) -> Tensor<T> {
    assert_eq!(maps.rank(), 4, "bilinear_pairs: maps must be (V, H, W, C)");
    let s = PairShape {
        views: maps.dim(0),
        h: maps.dim(1),
        w: maps.dim(2),
        c: maps.dim(3),
        n: pts.dim(1),
    };
    assert!(
        pts.rank() == 3 && pts.dim(0) == s.views && pts.dim(2) == 2,
        "bilinear_pairs: points must be (V, N, 2)"
    );
    assert!(
        pairs
            .iter()
            .all(|&(i, j)| (i as usize) < s.views && (j as usize) < s.n),
        "bilinear_pairs: pair out of range"
    );
    let out = bilinear_pairs_forward(s, maps.data(), pts.data(), pairs);
    let (m2, p2, pairs) = (maps.clone(), pts.clone(), pairs.to_vec());
    Tensor::from_op(
        out,
        vec![pairs.len(), s.c],
        "bilinear_pairs",
        vec![maps.clone(), pts.clone()],
        move |g, needs| {
            let (gm, gp) = bilinear_pairs_backward(
                s,
                m2.data(),
                p2.data(),
                &pairs,
                g.data(),
                (needs[0], needs[1]),
            );
            vec![
                needs[0].then(|| Tensor::from_vec(gm, m2.shape())),
                needs[1].then(|| Tensor::from_vec(gp, p2.shape())),
            ]
        },
    )
}
