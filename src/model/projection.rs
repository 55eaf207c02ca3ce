//! The projected grid both fusions share
//! (docs/reference.md, "Head: location points", "Voxel back-projection"): the grid of min-corner points, the projection of every voxel into every source view at
//! the stride-4 feature resolution ([`Projection`], [`Projected`]), and what a fusion returns ([`VolumeOut`]).

use nalgebra::{Matrix4, Vector4};

use crate::geometry::Camera;
use crate::tensor::{Float, Tensor};

/// Grid points: p(ix, iy, iz) = origin − n/2·v + (ix, iy, iz)·v (min corners), flattened with ix slowest and
/// iz fastest (docs/reference.md, "Head: location points"). Returns N x 3.
pub fn grid_points(origin: [f64; 3], n: [usize; 3], v: [f64; 3]) -> Vec<[f64; 3]> {
    let mut out = Vec::with_capacity(n[0] * n[1] * n[2]);
    for ix in 0..n[0] {
        for iy in 0..n[1] {
            for iz in 0..n[2] {
                let i = [ix, iy, iz];
                out.push(
                    [0, 1, 2].map(|a| origin[a] - n[a] as f64 / 2.0 * v[a] + i[a] as f64 * v[a]),
                );
            }
        }
    }
    out
}

/// The projection of every voxel into every view at feature resolution (stride `stride`).
#[derive(Clone, Debug)]
pub struct Projection {
    /// Views.
    pub v: usize,
    /// Voxels.
    pub n: usize,
    /// Continuous feature-pixel coordinates (u, v), (V·N) pairs.
    pub uv: Vec<[f64; 2]>,
    /// Camera depth z.
    pub z: Vec<f64>,
    /// 3x4 projection matrices (feature intrinsic · world-to-camera) per view.
    pub mats: Vec<Matrix4<f64>>,
}

/// Projects `points` with each camera's intrinsic divided by `stride` (docs/reference.md, "Voxel back-projection":
/// K4 = K with rows 0 and 1
/// divided by the stride ratio) and world-to-camera pose.
pub fn project(points: &[[f64; 3]], cams: &[Camera], stride: f64) -> Projection {
    let mats: Vec<Matrix4<f64>> = cams
        .iter()
        .map(|c| {
            let mut k = c.intrinsic;
            for col in 0..4 {
                k[(0, col)] /= stride;
                k[(1, col)] /= stride;
            }
            k * c.world_to_cam()
        })
        .collect();
    let n = points.len();
    let mut uv = Vec::with_capacity(cams.len() * n);
    let mut z = Vec::with_capacity(cams.len() * n);
    for m in &mats {
        for p in points {
            let q = m * Vector4::new(p[0], p[1], p[2], 1.0);
            z.push(q.z);
            uv.push([q.x / q.z, q.y / q.z]);
        }
    }
    Projection {
        v: cams.len(),
        n,
        uv,
        z,
        mats,
    }
}

/// The fused volume and what the head and the NeRF branch need from it.
pub struct VolumeOut<T: Float> {
    /// Fused features (C, X, Y, Z), zero where no view is valid.
    pub features: Tensor<T>,
    /// Valid views per voxel.
    pub count: Vec<u32>,
    /// Voxel positions used downstream: the PEOM selected positions p_s (N, 3), or the grid points.
    pub positions: Tensor<T>,
    /// PEOM offsets in feature pixels (V, N, 2), when PEOM is on.
    pub offsets: Option<Tensor<T>>,
    /// Per view and voxel, the feature pixel the view contributes from (V, N, 2): PEOM-adjusted, or the nearest
    /// pixel of the projection for `mean` fusion.
    pub pixels: Tensor<T>,
    /// Per view and voxel, the image pixel its colour is sampled at (V, N, 2): the nearest image pixel of the
    /// projection for `mean` fusion (NeRF-Det), 4 × the adjusted feature pixel for PEOM.
    pub color_pixels: Tensor<T>,
    /// Whether view v contributes to voxel n, `valid[v * N + n]`.
    pub valid: Vec<bool>,
}

/// Sinusoidal position encoding (docs/reference.md, "NeRF MLP"): [x, sin(2^k x_j), sin(2^k x_j + π/2)] with k-major
/// blocks,
/// k = 0..n_freq-1, no π factor: (N, 3) -> (N, 3 + 6·n_freq).
pub fn positional_encoding<T: Float>(x: &Tensor<T>, n_freq: usize) -> Tensor<T> {
    x.sinusoidal_encoding(n_freq)
}

/// What both fusions start from: the views' features and every voxel's projection into them.
pub struct Projected<'a, T: Float> {
    /// P2 features (V, C, Hf, Wf).
    pub feat: &'a Tensor<T>,
    /// The same, channel-last (V, Hf, Wf, C), as the fused kernels read them.
    pub hwc: Tensor<T>,
    /// Projected feature pixels (V, N, 2), clamped to ±1e6.
    pub uv: Tensor<T>,
    /// The projection (pixels and depths per view and voxel).
    pub proj: Projection,
    /// Grid points (N).
    pub pts: Vec<[f64; 3]>,
    /// Grid points as a tensor (N, 3).
    pub grid: Tensor<T>,
    /// The source cameras.
    pub cams: &'a [Camera],
    /// The grid origin.
    pub origin: [f64; 3],
}

impl<T: Float> Projected<'_, T> {
    /// (views, channels, feature height, feature width).
    pub fn dims(&self) -> (usize, usize, usize, usize) {
        let f = self.feat;
        (f.dim(0), f.dim(1), f.dim(2), f.dim(3))
    }
}

impl<T: Float> VolumeOut<T> {
    /// The positions of the voxels that some view sees (DIS's voxel-proximity term).
    pub fn seen_positions(&self) -> Vec<[f64; 3]> {
        let pos = self.positions.to_f64_vec();
        (0..self.count.len())
            .filter(|&j| self.count[j] > 0)
            .map(|j| [pos[3 * j], pos[3 * j + 1], pos[3 * j + 2]])
            .collect()
    }

    /// The same volume with its positions and pixels as constants: what the NeRF branch sees with
    /// `nerf.offset_gradient = false` (docs/decisions.md, "NeRF couplings"), so that its losses do not reach
    /// PEOM's offsets; the features keep their graph.
    pub fn with_constant_positions(&self) -> Self {
        Self {
            features: self.features.clone(),
            count: self.count.clone(),
            positions: self.positions.detach(),
            offsets: self.offsets.as_ref().map(Tensor::detach),
            pixels: self.pixels.detach(),
            color_pixels: self.color_pixels.detach(),
            valid: self.valid.clone(),
        }
    }
}

/// Feature stride of P2.
pub const FEATURE_STRIDE: f64 = 4.0;
