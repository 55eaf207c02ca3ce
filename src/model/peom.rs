//! PEOM, the Position-Enhanced Optimisation Module (paper §3.2;
//! docs/decisions.md, "PEOM in the released code", "PEOM position frame"): for each view i and voxel p,
//!
//! - Eq. 4, offsets: (Δu_i, Δv_i) = m·tanh(MLP(F_i(u′_i), PE(p))), m = `volume.max_offset` feature pixels;
//! - Eqs. 5–6, adjusted features: V_i(p) = bilinear(F_i, u′_i + Δ_i), differentiable in features and offsets;
//! - Eq. 7, max fusion: V_pooled(p) = channel-wise max over the valid views (`peom_pool = "mean"`: their mean);
//! - Eq. 8, position selection: i* = the valid view whose V_i(p) has the largest norm, p_s = its adjusted pixel
//!   lifted back to 3D at that view's depth;
//! - Eq. 9, lifting: V_encoded(p) = V_pooled(p) + Enc(PE(p_s)), with p_s in the frame `peom_encoding` says.
//!
//! The fused sampling / max / argmax kernels are `ops::fusion::bilinear_max` and `bilinear_mean_var`.

use crate::config::{PeomEncoding, PeomPool, VolumeConfig};
use crate::geometry::Camera;
use crate::model::nerf::mlp::encoded_dim;
use crate::model::projection::{
    FEATURE_STRIDE, Projected, Projection, VolumeOut, positional_encoding,
};
use crate::nn::layers::{Init, Linear};
use crate::nn::{Ctx, ParamStore};
use crate::ops::fusion::{bilinear_max, bilinear_mean_var};
use crate::tensor::{Float, SeededRng, Tensor};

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
        let pe = encoded_dim(PEOM_PE_FREQS);
        let h = cfg.offset_hidden;
        Self {
            off1: Linear::new(
                store,
                rng,
                &format!("{prefix}.offset_mlp.0"),
                c + pe,
                h,
                Init::Default,
            ),
            off2: Linear::new(
                store,
                rng,
                &format!("{prefix}.offset_mlp.2"),
                h,
                2,
                Init::Zeros,
            ),
            enc1: Linear::new(
                store,
                rng,
                &format!("{prefix}.pos_encoder.0"),
                pe,
                c,
                Init::Default,
            ),
            enc2: Linear::new(
                store,
                rng,
                &format!("{prefix}.pos_encoder.2"),
                c,
                c,
                Init::Default,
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

    /// PEOM fusion (Eqs. 4–9) of the projected views `p` into the voxel volume.
    pub fn fuse<T: Float>(
        &self,
        ctx: &Ctx<T>,
        cfg: &VolumeConfig,
        p: &Projected<T>,
    ) -> VolumeOut<T> {
        let (v, c, hf, wf) = p.dims();
        let (proj, n) = (&p.proj, p.pts.len());
        let [nx, ny, nz] = cfg.n_voxels;
        let vs = cfg.voxel_size;
        // Eq. 4's position input: absolute metres (`world`), or the position in the grid's own frame,
        // scaled to [-1, 1] (`relative`, `off`), which the random origin shift leaves unchanged
        let offset_pos = match cfg.peom_encoding {
            PeomEncoding::World => p.grid.clone(),
            PeomEncoding::Relative | PeomEncoding::Off => {
                let half: Vec<f64> = (0..3)
                    .map(|a| cfg.n_voxels[a] as f64 * vs[a] / 2.0)
                    .collect();
                let rel: Vec<f64> = p
                    .pts
                    .iter()
                    .flat_map(|q| [0, 1, 2].map(|a| (q[a] - p.origin[a]) / half[a]))
                    .collect();
                Tensor::<T>::from_f64s(&rel, &[n, 3])
            }
        };
        let off = if cfg.peom_offsets {
            let pe = positional_encoding(&offset_pos, PEOM_PE_FREQS);
            self.offsets(ctx, p.feat, &p.uv, &pe) // (V, N, 2)
        } else {
            Tensor::<T>::zeros(&[v, n, 2])
        };
        let adj = p.uv.add(&off);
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
        let (pooled, info) = match cfg.peom_pool {
            PeomPool::Max => bilinear_max(&p.hwc, &adj, &valid), // (N, C), Eqs. 5-7
            PeomPool::Mean => {
                // the selection (Eq. 8) still takes the view with the largest feature norm
                let (_, info) = crate::autograd::no_grad(|| bilinear_max(&p.hwc, &adj, &valid));
                let (mv, _) = bilinear_mean_var(&p.hwc, &adj, &valid);
                (mv.narrow(1, 0, c), info)
            }
        };
        let ps = selected_positions(&adj, &info.best_view, proj, p.cams, &p.pts);
        // Eq. 9: Enc(PE(p_s)) in the configured frame
        let enc = match cfg.peom_encoding {
            PeomEncoding::World => Some(positional_encoding(&ps, PEOM_PE_FREQS)),
            PeomEncoding::Relative => {
                let inv: Vec<f64> = vs.iter().map(|s| 1.0 / s).collect();
                let inv = Tensor::<T>::from_f64s(&inv, &[1, 3]);
                let disp = ps.sub(&p.grid).mul(&inv);
                Some(positional_encoding(&disp, PEOM_PE_FREQS))
            }
            PeomEncoding::Off => None,
        }
        .map(|pe| self.encode(ctx, &pe)); // (N, C)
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

/// Eq. 8 and the "B_Proj." of Fig. 3: the adjusted pixel of the selected view i*, lifted back to 3D at that
/// view's depth z (constant), p_s = R·((u·4 - cx)/fx·z, (v·4 - cy)/fy·z, z) + t in image-pixel units;
/// differentiable in the offsets. Voxels without a valid view keep their grid point.
fn selected_positions<T: Float>(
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
