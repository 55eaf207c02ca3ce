//! The voxel volume (docs/decisions.md, "Voxel grid", "PEOM in the released code"; docs/reference.md,
//! "Head: location points", "Voxel back-projection"): the grid of min-corner points, projection of
//! every voxel into every source view at the stride-4 feature resolution, and the two fusions — `mean`
//! (nearest pixel, masked mean, here) and `peom` (PEOM, paper §3.2, Eqs. 4–9: `model::peom`).

use nalgebra::{Matrix4, Vector4};

use crate::config::{Fusion, VolumeConfig};
use crate::geometry::Camera;
use crate::kernels::fusion::gather_mean;
use crate::model::peom::Peom;
use crate::nn::{Ctx, ParamStore};
use crate::tensor::{Float, SeededRng, Tensor};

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

/// The volume builder.
#[derive(Clone, Debug)]
pub struct Volume {
    /// Config.
    pub cfg: VolumeConfig,
    /// PEOM modules, when fusion = peom.
    pub peom: Option<Peom>,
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

impl Volume {
    /// Registers the volume's parameters (PEOM) under `prefix`.
    pub fn new<T: Float>(
        store: &mut ParamStore<T>,
        rng: &mut SeededRng,
        prefix: &str,
        c: usize,
        cfg: &VolumeConfig,
    ) -> Self {
        let peom = (cfg.fusion == Fusion::Peom)
            .then(|| Peom::new(store, rng, &format!("{prefix}.peom"), c, cfg));
        Self {
            cfg: cfg.clone(),
            peom,
        }
    }

    /// Builds the fused volume from P2 features `feat` (V, C, Hf, Wf) of views `cams` (intrinsics at image
    /// resolution) around `origin`.
    pub fn forward<T: Float>(
        &self,
        ctx: &Ctx<T>,
        feat: &Tensor<T>,
        cams: &[Camera],
        origin: [f64; 3],
    ) -> VolumeOut<T> {
        let v = feat.dim(0);
        let pts = grid_points(origin, self.cfg.n_voxels, self.cfg.voxel_size);
        let n = pts.len();
        let proj = project(&pts, cams, FEATURE_STRIDE);
        let grid =
            Tensor::<T>::from_f64s(&pts.iter().flatten().copied().collect::<Vec<_>>(), &[n, 3]);
        // projected feature pixels (V, N, 2), clamped so points behind or beside a camera stay finite
        let uv = Tensor::<T>::from_f64s(
            &proj
                .uv
                .iter()
                .flat_map(|p| [p[0].clamp(-1e6, 1e6), p[1].clamp(-1e6, 1e6)])
                .collect::<Vec<_>>(),
            &[v, n, 2],
        );
        let p = Projected {
            feat,
            hwc: feat.permute(&[0, 2, 3, 1]),
            uv,
            proj,
            pts,
            grid,
            cams,
            origin,
        };
        match &self.peom {
            None => self.mean_fusion(&p),
            Some(peom) => peom.fuse(ctx, &self.cfg, &p),
        }
    }

    /// `fusion = "mean"`: the nearest feature pixel (round half to even) of every view that sees the voxel, and
    /// their mean (docs/reference.md, "Voxel back-projection").
    fn mean_fusion<T: Float>(&self, p: &Projected<T>) -> VolumeOut<T> {
        let (v, c, hf, wf) = p.dims();
        let (proj, n) = (&p.proj, p.pts.len());
        let [nx, ny, nz] = self.cfg.n_voxels;
        // nearest pixel with round-half-even, valid inside the map and in front of the camera
        let pix: Vec<Option<u32>> = (0..v * n)
            .map(|i| {
                let [u, w] = proj.uv[i];
                let (ur, wr) = (u.round_ties_even(), w.round_ties_even());
                let ok =
                    proj.z[i] > 0.0 && ur >= 0.0 && wr >= 0.0 && ur < wf as f64 && wr < hf as f64;
                ok.then(|| (wr as usize * wf + ur as usize) as u32)
            })
            .collect();
        let count: Vec<u32> = (0..n)
            .map(|j| (0..v).filter(|&i| pix[i * n + j].is_some()).count() as u32)
            .collect();
        let vol = gather_mean(&p.hwc, &pix, n); // (N, C)
        // the NeRF branch samples its features at the same nearest pixel (NeRF-Det does)
        let rounded = |scale: f64| {
            Tensor::<T>::from_f64s(
                &proj
                    .uv
                    .iter()
                    .flat_map(|p| [0, 1].map(|a| (p[a] * scale).clamp(-1e6, 1e6).round_ties_even()))
                    .collect::<Vec<_>>(),
                &[v, n, 2],
            )
        };
        VolumeOut {
            features: vol.transpose(0, 1).reshape(&[c, nx, ny, nz]),
            count,
            positions: p.grid.clone(),
            offsets: None,
            pixels: rounded(1.0),
            color_pixels: rounded(FEATURE_STRIDE),
            valid: pix.iter().map(Option::is_some).collect(),
        }
    }
}
