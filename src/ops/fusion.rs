//! The multi-view fusion kernels of `kernels::fusion` as graph ops
//! (docs/decisions.md, "Memory and time at paper scale"): nearest-pixel mean, bilinear max with the winning view, the bilinear masked mean and variance over
//! views, and bilinear samples at chosen (view, point) pairs.

use crate::kernels::fusion::{
    MapsShape, MaxFusionInfo, bilinear_max_backward, bilinear_max_forward,
    bilinear_mean_var_backward, bilinear_mean_var_forward, bilinear_pairs_backward,
    bilinear_pairs_forward, gather_mean_backward, gather_mean_forward,
};
use crate::tensor::{Float, Tensor};

/// Mean over valid views of the nearest-pixel features: `feat` (V, H, W, C), `pix[v * N + n]` the flat pixel
/// index h·W + w of voxel n in view v (or None) -> (N, C), zero where no view is valid.
pub fn gather_mean<T: Float>(feat: &Tensor<T>, pix: &[Option<u32>], n: usize) -> Tensor<T> {
    assert_eq!(feat.rank(), 4, "gather_mean: features must be (V, H, W, C)");
    let (v, h, w, c) = (feat.dim(0), feat.dim(1), feat.dim(2), feat.dim(3));
    assert_eq!(pix.len(), v * n, "gather_mean: index size");
    let dims = (v, h * w * c, c);
    let (out, count) = gather_mean_forward(feat.data(), dims, pix, n);
    let pix = pix.to_vec();
    let fshape = feat.shape().to_vec();
    Tensor::from_op(
        out,
        vec![n, c],
        "gather_mean",
        vec![feat.clone()],
        move |g, _| {
            let gf = gather_mean_backward(g.data(), dims, &pix, &count);
            vec![Some(Tensor::from_vec(gf, &fshape))]
        },
    )
}

/// The shape of `maps` (V, H, W, C) and `pts` (V, N, 2), checked; `name` is the kernel's, for the message.
fn maps_shape<T: Float>(maps: &Tensor<T>, pts: &Tensor<T>, name: &str) -> MapsShape {
    assert_eq!(maps.rank(), 4, "{name}: maps must be (V, H, W, C)");
    let s = MapsShape {
        views: maps.dim(0),
        h: maps.dim(1),
        w: maps.dim(2),
        c: maps.dim(3),
        n: pts.dim(1),
    };
    assert!(
        pts.rank() == 3 && pts.dim(0) == s.views && pts.dim(2) == 2,
        "{name}: points must be (V, N, 2), got {:?}",
        pts.shape()
    );
    s
}

/// The graph node of a multi-view kernel with inputs (maps, points): `backward(g, wanted)` returns the raw
/// gradients of both, empty where not wanted.
fn maps_points_op<T: Float>(
    out: Vec<T>,
    shape: Vec<usize>,
    name: &'static str,
    (maps, pts): (&Tensor<T>, &Tensor<T>),
    backward: impl Fn(&[T], (bool, bool)) -> (Vec<T>, Vec<T>) + Send + Sync + 'static,
) -> Tensor<T> {
    let (mshape, pshape) = (maps.shape().to_vec(), pts.shape().to_vec());
    Tensor::from_op(
        out,
        shape,
        name,
        vec![maps.clone(), pts.clone()],
        move |g, needs| {
            let (gm, gp) = backward(g.data(), (needs[0], needs[1]));
            vec![
                needs[0].then(|| Tensor::from_vec(gm, &mshape)),
                needs[1].then(|| Tensor::from_vec(gp, &pshape)),
            ]
        },
    )
}

/// Bilinear sampling of `feat` (V, H, W, C) at `pts` (V, N, 2) pixel coordinates (x, y), max over the views
/// with `valid[v * N + n]` -> pooled (N, C) (0 where no view is valid), differentiable in the features and the
/// points; plus the per-voxel count and best view by feature norm (PEOM, paper Eqs. 5–8).
pub fn bilinear_max<T: Float>(
    feat: &Tensor<T>,
    pts: &Tensor<T>,
    valid: &[bool],
) -> (Tensor<T>, MaxFusionInfo) {
    let s = maps_shape(feat, pts, "bilinear_max");
    assert_eq!(valid.len(), s.views * s.n, "bilinear_max: validity size");
    let (pooled, winner, info) = bilinear_max_forward(s, feat.data(), pts.data(), valid);
    let (f2, p2) = (feat.clone(), pts.clone());
    let out = maps_points_op(
        pooled,
        vec![s.n, s.c],
        "bilinear_max",
        (feat, pts),
        move |g, want| bilinear_max_backward(s, f2.data(), p2.data(), &winner, g, want),
    );
    (out, info)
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
    let s = maps_shape(maps, pts, "bilinear_mean_var");
    assert_eq!(
        valid.len(),
        s.views * s.n,
        "bilinear_mean_var: validity size"
    );
    let (out, count) = bilinear_mean_var_forward(s, maps.data(), pts.data(), valid);
    let (m2, p2, valid, saved) = (maps.clone(), pts.clone(), valid.to_vec(), out.clone());
    let cnt = count.clone();
    let res = maps_points_op(
        out,
        vec![s.n, 2 * s.c],
        "bilinear_mean_var",
        (maps, pts),
        move |g, want| {
            let fwd = (saved.as_slice(), cnt.as_slice());
            bilinear_mean_var_backward(s, m2.data(), p2.data(), &valid, fwd, g, want)
        },
    );
    (res, count)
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
    let s = maps_shape(maps, pts, "bilinear_pairs");
    assert!(
        pairs
            .iter()
            .all(|&(i, j)| (i as usize) < s.views && (j as usize) < s.n),
        "bilinear_pairs: pair out of range"
    );
    let out = bilinear_pairs_forward(s, maps.data(), pts.data(), pairs);
    let (m2, p2, pairs) = (maps.clone(), pts.clone(), pairs.to_vec());
    maps_points_op(
        out,
        vec![pairs.len(), s.c],
        "bilinear_pairs",
        (maps, pts),
        move |g, want| bilinear_pairs_backward(s, m2.data(), p2.data(), &pairs, g, want),
    )
}
