//! The voxel volume (docs/decisions.md, "Voxel grid", "PEOM in the released code"; docs/reference.md,
//! "Head: location points", "Voxel back-projection"): the grid of min-corner points, projection of
//! every voxel into every source view at the stride-4 feature resolution, and the two fusions — `mean`
//! (nearest pixel, masked mean, here) and `peom` (PEOM, paper §3.2, Eqs. 4–9: `model::peom`).

use crate::config::{Fusion, VolumeConfig};
use crate::geometry::Camera;
use crate::model::peom::Peom;
pub use crate::model::projection::{
    FEATURE_STRIDE, Projected, Projection, VolumeOut, grid_points, positional_encoding, project,
};
use crate::nn::{Ctx, ParamStore};
use crate::ops::fusion::gather_mean;
use crate::tensor::{Float, SeededRng, Tensor};

/// The volume builder.
#[derive(Clone, Debug)]
pub struct Volume {
    /// Config.
    pub cfg: VolumeConfig,
    /// PEOM modules, when fusion = peom.
    pub peom: Option<Peom>,
}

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
