//! OOM, the Opacity Optimization Module (paper §3.3, Eqs. 19–22; docs/decisions.md, "OOM"), absent from the
//! released code. For each voxel j and its K = `nerf.oom_views` nearest valid source views i:
//!
//! - per-view opacity α_ij = 1 − exp(−σ(PE(p_j), g_ij)), where g_ij puts the single view's [rgb, mapped feature]
//!   in the mean slot and the multi-view exp(−var_j) in the variance slot (the density query does not depend on
//!   the view, so per-view opacities need per-view features);
//! - Eq. 19, consistency: L_opacity = (1/M) Σ_j Σ_i (α_ij − ᾱ_j)² over the M voxels with views;
//! - Eqs. 20–21, distance weighting: ᾱ^w_j = Σ_i w_ij α_ij / Σ_i w_ij, w_ij = 1 / (d_ij + 1e−5), d_ij = |c_i − p_j|
//!   as a function of the PEOM positions;
//! - Eq. 22: the volume is scaled by ᾱ^w_j instead of the multi-view α_j.

use rayon::prelude::*;

use crate::data::pipeline::ViewBatch;
use crate::model::nerf::{NerfBranch, SourceMaps, VoxelOpacity};
use crate::model::volume::VolumeOut;
use crate::nn::Ctx;
use crate::ops::fusion::bilinear_pairs;
use crate::tensor::{Float, Tensor};

/// OOM's per-voxel combination of per-view opacities `alpha` (P, 1) of pairs (view, `voxel[p]`) at camera
/// distances `dist` (P, 1): the distance-weighted opacity ᾱ^w_j = Σ_i w_ij α_ij / Σ_i w_ij with
/// w_ij = 1/(d_ij + 1e−5) (Eqs. 20-21), (N, 1), 0 for voxels without pairs; and the consistency loss (Eq. 19)
/// (1/M) Σ_j Σ_i (α_ij − ᾱ_j)², ᾱ_j the plain mean, M the voxels with pairs. Differentiable in both the
/// opacities and the distances (the distances follow the PEOM positions p_s).
pub fn oom_combine<T: Float>(
    alpha: &Tensor<T>,
    voxel: &[usize],
    dist: &Tensor<T>,
    n: usize,
) -> (Tensor<T>, Tensor<T>) {
    let mut k = vec![0.0; n];
    for &j in voxel {
        k[j] += 1.0;
    }
    let zeros = Tensor::<T>::zeros(&[n, 1]);
    let inv_k: Vec<f64> = k
        .iter()
        .map(|&c| if c > 0.0 { 1.0 / c } else { 0.0 })
        .collect();
    let mean = zeros
        .scatter_add(0, voxel, alpha)
        .mul(&Tensor::from_f64s(&inv_k, &[n, 1]));
    let dev = alpha.sub(&mean.index_select(0, voxel));
    let m = k.iter().filter(|&&c| c > 0.0).count().max(1) as f64;
    let consistency = dev.mul(&dev).sum_all().mul_scalar(1.0 / m);
    let w = dist.add_scalar(1e-5).powf(-1.0);
    let wsum = zeros.scatter_add(0, voxel, &w);
    let weighted = zeros.scatter_add(0, voxel, &alpha.mul(&w)).div(
        &wsum.add(&Tensor::from_f64s(
            &k.iter()
                .map(|&c| (c == 0.0) as u8 as f64)
                .collect::<Vec<_>>(),
            &[n, 1],
        )),
    );
    (weighted, consistency)
}

impl NerfBranch {
    /// The OOM voxel opacity (Eqs. 19–22) from the multi-view aggregate `g` (N, 2·(3 + M)); `has` (N, 1) is 1
    /// where some view sees the voxel (`has_t`).
    pub(super) fn oom_opacity<T: Float>(
        &self,
        ctx: &Ctx<T>,
        maps: &SourceMaps<T>,
        vol: &VolumeOut<T>,
        batch: &ViewBatch,
        g: &Tensor<T>,
        has_t: &Tensor<T>,
    ) -> VoxelOpacity<T> {
        let n = vol.count.len();
        let rgb_px = &vol.color_pixels;
        // OOM: the K nearest valid views of each voxel (ties by index), their single-view features in the mean
        // slot and the multi-view exp(−var) in the var slot
        let v = batch.cameras.len();
        let pos = vol.positions.data();
        let centers: Vec<[f64; 3]> = batch
            .cameras
            .iter()
            .map(|c| {
                let o = c.center();
                [o.x, o.y, o.z]
            })
            .collect();
        // per voxel (in parallel, in voxel order) its K nearest valid views
        let k = self.cfg.oom_views;
        let pairs: Vec<(u32, u32)> = (0..n)
            .into_par_iter()
            .flat_map_iter(|j| {
                let p = [3 * j, 3 * j + 1, 3 * j + 2].map(|q| pos[q].as_f64());
                let mut views: Vec<(f64, usize)> = (0..v)
                    .filter(|&i| vol.valid[i * n + j])
                    .map(|i| {
                        let d =
                            ((0..3).map(|a| (centers[i][a] - p[a]).powi(2)).sum::<f64>()).sqrt();
                        (d, i)
                    })
                    .collect();
                views.sort_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal));
                views.truncate(k);
                views.into_iter().map(move |(_, i)| (i as u32, j as u32))
            })
            .collect();
        let pair_view: Vec<usize> = pairs.iter().map(|&(i, _)| i as usize).collect();
        let pair_voxel: Vec<usize> = pairs.iter().map(|&(_, j)| j as usize).collect();
        // each pair's single-view colour and mapped feature, sampled at that pair only: (P, 3 + M)
        let x = Tensor::concat(
            &[
                bilinear_pairs(&maps.rgb, rgb_px, &pairs),
                bilinear_pairs(&maps.feat, &vol.pixels, &pairs),
            ],
            1,
        );
        let xw = x.dim(1);
        let varslot = g.narrow(1, xw, xw).index_select(0, &pair_voxel);
        let gij = Tensor::concat(&[x, varslot], 1);
        let pij = vol.positions.index_select(0, &pair_voxel);
        // each voxel's position encoded once, then repeated for its pairs
        let pe = self
            .mlp
            .encode_positions(&vol.positions)
            .index_select(0, &pair_voxel);
        let sigma = self.mlp.query_density_encoded(ctx, &pe, &gij); // (P, 1)
        let a = sigma.neg().exp().neg().add_scalar(1.0); // α_ij
        // d_ij = |c_i − p_s,j| as a function of the positions, so the weights pass gradients to the offsets
        let cij: Vec<f64> = pair_view.iter().flat_map(|&i| centers[i]).collect();
        let cij = Tensor::<T>::from_f64s(&cij, &[pair_view.len(), 3]);
        let diff = pij.sub(&cij);
        let dist = diff.mul(&diff).sum_axis(1, true).sqrt();
        let (weighted, consistency) = oom_combine(&a, &pair_voxel, &dist, n);
        VoxelOpacity {
            opacity: weighted.mul(has_t),
            consistency: Some(consistency),
        }
    }
}
