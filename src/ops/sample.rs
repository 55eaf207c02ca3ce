//! Bilinear and trilinear sampling at continuous points and `grid_sample` (PyTorch's normalised coordinates,
//! align_corners true and false) as graph ops over the raw stencils of `kernels::sample`, differentiable in
//! the map and the points.

use crate::kernels::sample::{sample_backward_map, sample_backward_points, sample_forward};
use crate::tensor::{Float, Tensor};

fn sample_op<T: Float>(
    map: &Tensor<T>,
    pts: &Tensor<T>,
    d: usize,
    name: &'static str,
) -> Tensor<T> {
    assert_eq!(
        map.rank(),
        d + 2,
        "{name}: map must be (N, C, {d} spatial dims), got {:?}",
        map.shape()
    );
    assert!(
        pts.rank() == 3 && pts.dim(2) == d,
        "{name}: points must be (N, P, {d}), got {:?}",
        pts.shape()
    );
    let (n, c) = (map.dim(0), map.dim(1));
    assert_eq!(
        pts.dim(0),
        n,
        "{name}: batch sizes of map and points differ"
    );
    let p = pts.dim(1);
    let dims = map.shape()[2..].to_vec();
    let (out, sts) = sample_forward(map.data(), n, c, &dims, pts.data(), p);
    let (m, pt) = (map.clone(), pts.clone());
    Tensor::from_op(
        out,
        vec![n, c, p],
        name,
        vec![map.clone(), pts.clone()],
        move |g, needs| {
            let gd = g.data();
            let gmap = needs[0].then(|| {
                let gm = sample_backward_map(gd, (m.numel(), c, p), &dims, &sts);
                Tensor::from_vec(gm, m.shape())
            });
            let gpts = needs[1].then(|| {
                let gp = sample_backward_points(gd, m.data(), (c, p), &dims, &sts);
                Tensor::from_vec(gp, pt.shape())
            });
            vec![gmap, gpts]
        },
    )
}

impl<T: Float> Tensor<T> {
    /// Bilinear sampling of `self` (N, C, H, W) at pixel-index points `pts` (N, P, 2) given as (x, y), with zero
    /// padding -> (N, C, P). Differentiable in the map and the points. Same values as `grid_sample` with
    /// `align_corners=True` after mapping x = (gx + 1)/2 · (W - 1).
    pub fn bilinear_sample(&self, pts: &Tensor<T>) -> Tensor<T> {
        sample_op(self, pts, 2, "bilinear_sample")
    }

    /// Trilinear sampling of `self` (N, C, D, H, W) at index points `pts` (N, P, 3) given as (x, y, z) (x along
    /// W, z along D), with zero padding -> (N, C, P). Differentiable in the grid and the points.
    pub fn trilinear_sample(&self, pts: &Tensor<T>) -> Tensor<T> {
        sample_op(self, pts, 3, "trilinear_sample")
    }

    /// PyTorch `grid_sample(input, grid, mode="bilinear", padding_mode="zeros", align_corners)` for
    /// input (N, C, H, W) and grid (N, Ho, Wo, 2) in normalised [-1, 1] coordinates -> (N, C, Ho, Wo).
    pub fn grid_sample(&self, grid: &Tensor<T>, align_corners: bool) -> Tensor<T> {
        assert!(
            grid.rank() == 4 && grid.dim(3) == 2,
            "grid_sample: grid must be (N, Ho, Wo, 2)"
        );
        let (h, w) = (self.dim(2) as f64, self.dim(3) as f64);
        // x = a_x gx + b_x, y = a_y gy + b_y
        let (ax, bx, ay, by) = if align_corners {
            (
                (w - 1.0) / 2.0,
                (w - 1.0) / 2.0,
                (h - 1.0) / 2.0,
                (h - 1.0) / 2.0,
            )
        } else {
            (w / 2.0, (w - 1.0) / 2.0, h / 2.0, (h - 1.0) / 2.0)
        };
        let scale = Tensor::from_f64s(&[ax, ay], &[2]);
        let shift = Tensor::from_f64s(&[bx, by], &[2]);
        let (n, ho, wo) = (grid.dim(0), grid.dim(1), grid.dim(2));
        let pix = grid.mul(&scale).add(&shift).reshape(&[n, ho * wo, 2]);
        self.bilinear_sample(&pix)
            .reshape(&[n, self.dim(1), ho, wo])
    }
}
