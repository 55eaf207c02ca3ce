//! The voxel volume (docs/decisions.md, "Voxel grid", "PEOM in the released code"; docs/reference.md,
//! "Head: location points", "Voxel back-projection"): the grid of min-corner points, projection of
//! every voxel into every source view at the stride-4 feature resolution, and the two fusions — `mean`
//! (nearest pixel, masked mean) and `peom` (PEOM, paper §3.2, Eqs. 4–9).

use nalgebra::{Matrix4, Vector4};

use crate::config::{Fusion, PeomEncoding, PeomPool, VolumeConfig};
use crate::geometry::Camera;
use crate::kernels::fusion::{bilinear_max, bilinear_mean_var, gather_mean};
use crate::nn::layers::{Init, Linear};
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

/// PEOM parameters (paper §3.2): the offset MLP (Eq. 4) and the position encoder (Eq. 9).
#[derive(Clone, Debug)]
pub struct Peom {
    off1: Linear,
    off2: Linear,
    enc1: Linear,
    enc2: Linear,
    max_offset: f64,
    hidden: usize,
}

/// Frequencies of the PEOM position encoding (63 dims).
pub const PEOM_PE_FREQS: usize = 10;

impl Peom {
    /// Registers PEOM under `prefix` for `c`-channel features.
    pub fn new<T: Float>(
        store: &mut ParamStore<T>,
        rng: &mut SeededRng,
        prefix: &str,
        c: usize,
        cfg: &VolumeConfig,
    ) -> Self {
        let pe = 3 + 6 * PEOM_PE_FREQS;
        let h = cfg.offset_hidden;
        Self {
            off1: Linear::new(
                store,
                rng,
                &format!("{prefix}.offset_mlp.0"),
                c + pe,
                h,
                true,
                Init::Default,
                true,
            ),
            off2: Linear::new(
                store,
                rng,
                &format!("{prefix}.offset_mlp.2"),
                h,
                2,
                true,
                Init::Zeros,
                true,
            ),
            enc1: Linear::new(
                store,
                rng,
                &format!("{prefix}.pos_encoder.0"),
                pe,
                c,
                true,
                Init::Default,
                true,
            ),
            enc2: Linear::new(
                store,
                rng,
                &format!("{prefix}.pos_encoder.2"),
                c,
                c,
                true,
                Init::Default,
                true,
            ),
            max_offset: cfg.max_offset,
            hidden: h,
        }
    }

    /// Eq. 4 in its exact cheap form: Δ = m·tanh(W2·ReLU(bilinear(W_f * F, u') + W_p·PE(p) + b1) + b2), where the
    /// feature part W_f of the first layer is applied as a 1x1 conv to each map once (bilinear sampling is
    /// linear, so this equals applying the layer to the sampled features). feat (V, C, H, W), pts (V, N, 2),
    /// pe (N, 63) -> (V, N, 2) offsets in feature pixels.
    pub fn offsets<T: Float>(
        &self,
        ctx: &Ctx<T>,
        feat: &Tensor<T>,
        pts: &Tensor<T>,
        pe: &Tensor<T>,
    ) -> Tensor<T> {
        let c = feat.dim(1);
        let w1 = ctx.p(&format!("{}.weight", self.off1.name)); // (h, C + 63)
        let b1 = ctx.p(&format!("{}.bias", self.off1.name));
        let wf = w1.narrow(1, 0, c).reshape(&[self.hidden, c, 1, 1]);
        let wp = w1.narrow(1, c, w1.dim(1) - c);
        let g = feat.conv2d(&wf, None, [1, 1], [0, 0]); // (V, h, H, W)
        let sampled = g.bilinear_sample(pts); // (V, h, N)
        let pos = pe.linear(&wp, Some(&b1)).transpose(0, 1).unsqueeze(0); // (1, h, N)
        let hid = sampled.add(&pos).relu().permute(&[0, 2, 1]); // (V, N, h)
        self.off2
            .forward(ctx, &hid)
            .tanh()
            .mul_scalar(self.max_offset)
    }

    /// Eq. 9: Enc(PE(p_s)) = Linear(63 -> C) -> ReLU -> Linear(C -> C).
    pub fn encode<T: Float>(&self, ctx: &Ctx<T>, pe: &Tensor<T>) -> Tensor<T> {
        self.enc2.forward(ctx, &self.enc1.forward(ctx, pe).relu())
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
        let (v, c, hf, wf) = (feat.dim(0), feat.dim(1), feat.dim(2), feat.dim(3));
        let pts = grid_points(origin, self.cfg.n_voxels, self.cfg.voxel_size);
        let n = pts.len();
        let proj = project(&pts, cams, FEATURE_STRIDE);
        let grid =
            Tensor::<T>::from_f64s(&pts.iter().flatten().copied().collect::<Vec<_>>(), &[n, 3]);
        let hwc = feat.permute(&[0, 2, 3, 1]); // (V, H, W, C)
        // projected feature pixels (V, N, 2), clamped so points behind or beside a camera stay finite
        let uv = Tensor::<T>::from_f64s(
            &proj
                .uv
                .iter()
                .flat_map(|p| [p[0].clamp(-1e6, 1e6), p[1].clamp(-1e6, 1e6)])
                .collect::<Vec<_>>(),
            &[v, n, 2],
        );
        let [nx, ny, nz] = self.cfg.n_voxels;
        match &self.peom {
            None => {
                // nearest pixel with round-half-even, valid inside the map and in front of the camera
                let pix: Vec<Option<u32>> = (0..v * n)
                    .map(|i| {
                        let [u, w] = proj.uv[i];
                        let (ur, wr) = (u.round_ties_even(), w.round_ties_even());
                        let ok = proj.z[i] > 0.0
                            && ur >= 0.0
                            && wr >= 0.0
                            && ur < wf as f64
                            && wr < hf as f64;
                        ok.then(|| (wr as usize * wf + ur as usize) as u32)
                    })
                    .collect();
                let count: Vec<u32> = (0..n)
                    .map(|j| (0..v).filter(|&i| pix[i * n + j].is_some()).count() as u32)
                    .collect();
                let vol = gather_mean(&hwc, &pix, n); // (N, C)
                // the NeRF branch samples its features at the same nearest pixel (NeRF-Det does)
                let rounded = |scale: f64| {
                    Tensor::<T>::from_f64s(
                        &proj
                            .uv
                            .iter()
                            .flat_map(|p| {
                                [0, 1].map(|a| (p[a] * scale).clamp(-1e6, 1e6).round_ties_even())
                            })
                            .collect::<Vec<_>>(),
                        &[v, n, 2],
                    )
                };
                VolumeOut {
                    features: vol.transpose(0, 1).reshape(&[c, nx, ny, nz]),
                    count,
                    positions: grid,
                    offsets: None,
                    pixels: rounded(1.0),
                    color_pixels: rounded(FEATURE_STRIDE),
                    valid: pix.iter().map(Option::is_some).collect(),
                }
            }
            Some(peom) => {
                let vs = self.cfg.voxel_size;
                // Eq. 4's position input: absolute metres (`world`), or the position in the grid's own frame,
                // scaled to [-1, 1] (`relative`, `off`), which the random origin shift leaves unchanged
                let offset_pos = match self.cfg.peom_encoding {
                    PeomEncoding::World => grid.clone(),
                    PeomEncoding::Relative | PeomEncoding::Off => {
                        let half: Vec<f64> = (0..3)
                            .map(|a| self.cfg.n_voxels[a] as f64 * vs[a] / 2.0)
                            .collect();
                        let rel: Vec<f64> = pts
                            .iter()
                            .flat_map(|p| [0, 1, 2].map(|a| (p[a] - origin[a]) / half[a]))
                            .collect();
                        Tensor::<T>::from_f64s(&rel, &[n, 3])
                    }
                };
                let off = if self.cfg.peom_offsets {
                    let pe = positional_encoding(&offset_pos, PEOM_PE_FREQS);
                    peom.offsets(ctx, feat, &uv, &pe) // (V, N, 2)
                } else {
                    Tensor::<T>::zeros(&[v, n, 2])
                };
                let adj = uv.add(&off);
                let ad = adj.data();
                let valid: Vec<bool> = (0..v * n)
                    .map(|i| {
                        let (x, y) = (ad[2 * i].as_f64(), ad[2 * i + 1].as_f64());
                        proj.z[i] > 0.0
                            && x >= 0.0
                            && y >= 0.0
                            && x <= (wf - 1) as f64
                            && y <= (hf - 1) as f64
                    })
                    .collect();
                let (pooled, info) = match self.cfg.peom_pool {
                    PeomPool::Max => bilinear_max(&hwc, &adj, &valid), // (N, C), Eqs. 5-7
                    PeomPool::Mean => {
                        // the selection (Eq. 8) still takes the view with the largest feature norm
                        let (_, info) =
                            crate::autograd::no_grad(|| bilinear_max(&hwc, &adj, &valid));
                        let (mv, _) = bilinear_mean_var(&hwc, &adj, &valid);
                        (mv.narrow(1, 0, c), info)
                    }
                };
                let ps = self.selected_positions(&adj, &info.best_view, &proj, cams, &pts);
                // Eq. 9: Enc(PE(p_s)) in the configured frame
                let enc = match self.cfg.peom_encoding {
                    PeomEncoding::World => Some(positional_encoding(&ps, PEOM_PE_FREQS)),
                    PeomEncoding::Relative => {
                        let inv: Vec<f64> = vs.iter().map(|s| 1.0 / s).collect();
                        let inv = Tensor::<T>::from_f64s(&inv, &[1, 3]);
                        let disp = ps.sub(&grid).mul(&inv);
                        Some(positional_encoding(&disp, PEOM_PE_FREQS))
                    }
                    PeomEncoding::Off => None,
                }
                .map(|pe| peom.encode(ctx, &pe)); // (N, C)
                let mask = Tensor::<T>::from_vec(
                    info.count
                        .iter()
                        .map(|&k| if k > 0 { T::one() } else { T::zero() })
                        .collect(),
                    &[n, 1],
                );
                let vol = match enc {
                    Some(e) => pooled.add(&e).mul(&mask),
                    None => pooled.mul(&mask),
                };
                VolumeOut {
                    features: vol.transpose(0, 1).reshape(&[c, nx, ny, nz]),
                    count: info.count,
                    positions: ps,
                    offsets: Some(off),
                    color_pixels: adj.mul_scalar(FEATURE_STRIDE),
                    pixels: adj,
                    valid,
                }
            }
        }
    }

    /// Eq. 8 and the "B_Proj." of Fig. 3: the adjusted pixel of the selected view i*, lifted back to 3D at that
    /// view's depth z (constant), p_s = R·((u·4 - cx)/fx·z, (v·4 - cy)/fy·z, z) + t in image-pixel units;
    /// differentiable in the offsets. Voxels without a valid view keep their grid point.
    fn selected_positions<T: Float>(
        &self,
        adj: &Tensor<T>,
        best: &[u32],
        proj: &Projection,
        cams: &[Camera],
        pts: &[[f64; 3]],
    ) -> Tensor<T> {
        let n = proj.n;
        // gather (u, v) of the best view per voxel: index into (V, N, 2) along axis 0
        let idx: Vec<usize> = (0..n)
            .flat_map(|j| [best[j].min(proj.v as u32 - 1) as usize; 2])
            .collect();
        let sel = adj.gather(0, &idx, &[1, n, 2]).reshape(&[n, 2]);
        // p_s = u·A0 + v·A1 + B (per-voxel constants)
        let (mut a0, mut a1, mut b) = (vec![0.0; n * 3], vec![0.0; n * 3], vec![0.0; n * 3]);
        for j in 0..n {
            if best[j] == u32::MAX {
                b[3 * j..3 * j + 3].copy_from_slice(&pts[j]);
                continue;
            }
            let vi = best[j] as usize;
            let cam = &cams[vi];
            let (fx, fy, cx, cy) = cam.fxfycxcy();
            let z = proj.z[vi * n + j];
            let r = cam.rotation();
            let t = cam.center();
            // image pixel = feature pixel · stride
            let s = FEATURE_STRIDE;
            for k in 0..3 {
                a0[3 * j + k] = r[(k, 0)] * s * z / fx;
                a1[3 * j + k] = r[(k, 1)] * s * z / fy;
                b[3 * j + k] =
                    -r[(k, 0)] * cx * z / fx - r[(k, 1)] * cy * z / fy + r[(k, 2)] * z + t[k];
            }
        }
        let u = sel.narrow(1, 0, 1);
        let vv = sel.narrow(1, 1, 1);
        let a0 = Tensor::<T>::from_f64s(&a0, &[n, 3]);
        let a1 = Tensor::<T>::from_f64s(&a1, &[n, 3]);
        let b = Tensor::<T>::from_f64s(&b, &[n, 3]);
        u.mul(&a0).add(&vv.mul(&a1)).add(&b)
    }
}
