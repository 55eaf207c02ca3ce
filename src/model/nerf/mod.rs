//! The NeRF branch (paper §3.3; docs/decisions.md, "NeRF branch", "DIS", "OOM"; docs/reference.md, "Voxel opacity",
//! "NeRF MLP", "NeRF rendering"): the shared `mapping` Linear and
//! [`mlp::VanillaNerf`], the voxel opacity that scales the volume (NeRF-Det mechanism, or OOM's
//! distance-weighted per-view opacity with its consistency loss), and the rendering of target rays with
//! uniform or Double Importance Sampling, supervised by the photometric and depth losses.
//!
//! Decisions (docs/decisions.md, "NeRF branch"): the multi-view mean and variance are taken over the
//! valid views only (the reference lets invalid views contribute the mapping bias and, for the variance, all
//! views); voxels sample colours and features bilinearly at the same pixel the volume used (PEOM-adjusted);
//! rays are drawn from the target pixels with depth > 0 with the batch's seed (from every pixel of a view without
//! a depth map, whose rays then train L_c only); a ray counts in the losses when
//! more than S/16 of its S samples are seen by at least two views (the reference's 8 of 128).

pub mod dis;
pub mod mlp;
pub mod oom;
pub mod render;

pub use oom::oom_combine;

use nalgebra::Vector4;

use crate::config::{NerfConfig, Sampler};
use crate::data::pipeline::ViewBatch;
use crate::model::volume::VolumeOut;
use crate::nn::layers::{Init, Linear};
use crate::nn::{Ctx, ParamStore};
use crate::ops::fusion::bilinear_mean_var;
use crate::tensor::{Float, SeededRng, Tensor};
use mlp::VanillaNerf;
use render::{masked_losses, stratified_depths, volume_render_floor};

/// The ground truth of a ray batch: colours (R·3, RGB in [0, 1]) and depths (R, metres; 0 = unknown).
#[derive(Clone, Copy, Debug)]
pub struct RayTargets<'a> {
    /// Target colours.
    pub rgb: &'a [f64],
    /// Target depths.
    pub depth: &'a [f64],
}

/// The NeRF branch's modules.
#[derive(Clone, Debug)]
pub struct NerfBranch {
    /// Config.
    pub cfg: NerfConfig,
    mapping: Linear,
    /// The shared MLP.
    pub mlp: VanillaNerf,
}

/// Channel-last maps of one scene: source colours at image resolution and mapped P2 features.
pub struct SourceMaps<T: Float> {
    /// (V, H, W, 3) colours in [0, 1].
    pub rgb: Tensor<T>,
    /// (V, Hf, Wf, M) mapped features.
    pub feat: Tensor<T>,
    /// Image size (h, w) without padding.
    pub image_hw: (usize, usize),
}

/// What the voxel part returns.
pub struct VoxelOpacity<T: Float> {
    /// Opacity per voxel (N, 1): α, or OOM's distance-weighted ᾱ^w; 0 where no view is valid.
    pub opacity: Tensor<T>,
    /// OOM consistency loss (Eq. 19), when OOM is on.
    pub consistency: Option<Tensor<T>>,
}

/// The rendered rays of a training step.
pub struct RayOutput<T: Float> {
    /// Photometric loss L_c.
    pub rgb_loss: Tensor<T>,
    /// Depth loss L_d.
    pub depth_loss: Tensor<T>,
    /// Rendered colours (R, 3).
    pub rgb: Tensor<T>,
    /// Rendered depths (R).
    pub depth: Tensor<T>,
    /// Rays that count in the losses.
    pub mask: Vec<bool>,
    /// The sample depths the rays were rendered at, (R, S) row-major.
    pub sample_depths: Vec<f64>,
}

/// A whole target view rendered without gradient, beside its ground truth.
#[derive(Clone, Debug)]
pub struct RenderedView {
    /// Ray grid (rows, cols).
    pub grid: (usize, usize),
    /// Rendered colours in [0, 1], row-major.
    pub rgb: Vec<[f32; 3]>,
    /// Rendered depths (m).
    pub depth: Vec<f32>,
    /// Ground-truth colours.
    pub gt_rgb: Vec<[f32; 3]>,
    /// Ground-truth depths (0 = unknown).
    pub gt_depth: Vec<f32>,
    /// PSNR (dB) of the colours over all pixels.
    pub psnr: f64,
    /// Depth RMSE (m) over pixels with ground-truth depth.
    pub depth_rmse: f64,
}

/// [mean, exp(−var)] from a (P, 2C) mean/var block, zero var-slot where `count` is 0 (var = 1e6 there).
fn mean_and_expvar<T: Float>(mv: &Tensor<T>, count: &[u32]) -> (Tensor<T>, Tensor<T>) {
    let c = mv.dim(1) / 2;
    let has: Vec<f64> = count.iter().map(|&k| (k > 0) as u8 as f64).collect();
    let m = Tensor::<T>::from_f64s(&has, &[count.len(), 1]);
    (mv.narrow(1, 0, c), mv.narrow(1, c, c).neg().exp().mul(&m))
}

impl NerfBranch {
    /// Registers `mapping` (C -> M, PyTorch default init) and `nerf_mlp.mlp.*`.
    pub fn new<T: Float>(
        store: &mut ParamStore<T>,
        rng: &mut SeededRng,
        c: usize,
        cfg: &NerfConfig,
    ) -> Self {
        let mapping = Linear::new(
            store,
            rng,
            "mapping",
            c,
            cfg.mapping_channels,
            Init::Default,
        );
        let mlp = VanillaNerf::new(
            store,
            rng,
            "nerf_mlp.mlp",
            2 * (3 + cfg.mapping_channels),
            cfg,
        );
        Self {
            cfg: cfg.clone(),
            mapping,
            mlp,
        }
    }

    /// Maps P2 (V, C, Hf, Wf) with the shared Linear (as a 1x1 conv) and puts maps channel-last.
    pub fn source_maps<T: Float>(
        &self,
        ctx: &Ctx<T>,
        p2: &Tensor<T>,
        batch: &ViewBatch,
    ) -> SourceMaps<T> {
        let w = ctx.p(&format!("{}.weight", self.mapping.name));
        let b = ctx.p(&format!("{}.bias", self.mapping.name));
        let (m, c) = (w.dim(0), w.dim(1));
        let feat = p2.conv2d(&w.reshape(&[m, c, 1, 1]), Some(&b), [1, 1], [0, 0]);
        SourceMaps {
            rgb: batch.colors.cast::<T>().permute(&[0, 2, 3, 1]),
            feat: feat.permute(&[0, 2, 3, 1]),
            image_hw: batch.image_hw,
        }
    }

    /// Per-point NeRF feature g = [mean (3 + M), exp(−var) (3 + M)] over the views, from colour pixels `rgb_px`
    /// and feature pixels `feat_px` (V, P, 2) with `valid`. Returns (g (P, 2(3+M)), count).
    fn aggregate<T: Float>(
        &self,
        maps: &SourceMaps<T>,
        rgb_px: &Tensor<T>,
        feat_px: &Tensor<T>,
        valid: &[bool],
    ) -> (Tensor<T>, Vec<u32>) {
        let (mv_rgb, count) = bilinear_mean_var(&maps.rgb, rgb_px, valid);
        let (mv_feat, _) = bilinear_mean_var(&maps.feat, feat_px, valid);
        let (m0, v0) = mean_and_expvar(&mv_rgb, &count);
        let (m1, v1) = mean_and_expvar(&mv_feat, &count);
        (Tensor::concat(&[m0, m1, v0, v1], 1), count)
    }

    /// Voxel opacity (docs/reference.md, "Voxel opacity"; OOM, Eqs. 19-22 in `oom.rs`, when `oom`): density at the volume's
    /// positions p_s from the
    /// multi-view feature there.
    pub fn voxel_opacity<T: Float>(
        &self,
        ctx: &Ctx<T>,
        maps: &SourceMaps<T>,
        vol: &VolumeOut<T>,
        batch: &ViewBatch,
    ) -> VoxelOpacity<T> {
        let rgb_px = &vol.color_pixels;
        let (g, count) = self.aggregate(maps, rgb_px, &vol.pixels, &vol.valid);
        let n = count.len();
        let has: Vec<f64> = count.iter().map(|&k| (k > 0) as u8 as f64).collect();
        let has_t = Tensor::<T>::from_f64s(&has, &[n, 1]);
        if !self.cfg.oom {
            let sigma = self.mlp.query_density(ctx, &vol.positions, &g);
            let alpha = sigma.neg().exp().neg().add_scalar(1.0).mul(&has_t);
            return VoxelOpacity {
                opacity: alpha,
                consistency: None,
            };
        }
        self.oom_opacity(ctx, maps, vol, batch, &g, &has_t)
    }

    /// The factor that scales the volume (Eq. 22): the opacity α (N, 1), blended from 1 towards α over the
    /// first `gate_warmup_steps` training steps, (1 − t) + t·α with t = step / K
    /// (docs/decisions.md, "NeRF couplings"). Outside training (`step` = `None`) and after the warm-up it is α.
    pub fn gate<T: Float>(&self, opacity: &Tensor<T>, step: Option<u64>) -> Tensor<T> {
        let k = self.cfg.gate_warmup_steps;
        match step {
            Some(s) if s < k => {
                let t = s as f64 / k as f64;
                opacity.mul_scalar(t).add_scalar(1.0 - t)
            }
            _ => opacity.clone(),
        }
    }

    /// Projects world points into every source view: colour pixels and feature pixels (V, P, 2) and validity
    /// (in front, inside the unpadded image), docs/reference.md, "NeRF rendering" (projector), with align-corners
    /// feature scaling.
    fn project_points<T: Float>(
        &self,
        pts: &[[f64; 3]],
        batch: &ViewBatch,
        maps: &SourceMaps<T>,
    ) -> (Tensor<T>, Tensor<T>, Vec<bool>) {
        let (h, w) = maps.image_hw;
        let (hf, wf) = (maps.feat.dim(1), maps.feat.dim(2));
        let sx = (wf.max(2) - 1) as f64 / (w.max(2) - 1) as f64;
        let sy = (hf.max(2) - 1) as f64 / (h.max(2) - 1) as f64;
        let v = batch.cameras.len();
        let n = pts.len();
        let mut rgb = Vec::with_capacity(v * n * 2);
        let mut feat = Vec::with_capacity(v * n * 2);
        let mut valid = Vec::with_capacity(v * n);
        for cam in &batch.cameras {
            let m = cam.intrinsic * cam.world_to_cam();
            for p in pts {
                let q = m * Vector4::new(p[0], p[1], p[2], 1.0);
                let px = (q.x / q.z.max(1e-8)).clamp(-1e6, 1e6);
                let py = (q.y / q.z.max(1e-8)).clamp(-1e6, 1e6);
                valid.push(
                    q.z > 0.0
                        && px >= 0.0
                        && py >= 0.0
                        && px <= (w - 1) as f64
                        && py <= (h - 1) as f64,
                );
                rgb.extend([px, py]);
                feat.extend([px * sx, py * sy]);
            }
        }
        (
            Tensor::from_f64s(&rgb, &[v, n, 2]),
            Tensor::from_f64s(&feat, &[v, n, 2]),
            valid,
        )
    }

    /// Colour and density at the samples `z` (R·S) of rays (origins, dirs): (rgb (R, S, 3), σ (R, S), pixel mask).
    fn shade<T: Float>(
        &self,
        ctx: &Ctx<T>,
        maps: &SourceMaps<T>,
        batch: &ViewBatch,
        rays: &[([f64; 3], [f64; 3])],
        z: &[f64],
    ) -> (Tensor<T>, Tensor<T>, Vec<bool>) {
        let r = rays.len();
        let s = z.len() / r;
        let pts: Vec<[f64; 3]> = (0..r * s)
            .map(|i| {
                let (o, d) = &rays[i / s];
                [0, 1, 2].map(|a| o[a] + z[i] * d[a])
            })
            .collect();
        let (rgb_px, feat_px, valid) = self.project_points(&pts, batch, maps);
        let (g, count) = self.aggregate(maps, &rgb_px, &feat_px, &valid);
        let x = Tensor::<T>::from_f64s(
            &pts.iter().flatten().copied().collect::<Vec<_>>(),
            &[r * s, 3],
        );
        let dirs: Vec<f64> = (0..r * s).flat_map(|i| rays[i / s].1).collect();
        let (rgb, sigma) = self
            .mlp
            .forward(ctx, &x, &Tensor::from_f64s(&dirs, &[r * s, 3]), &g);
        let pix_mask = count.iter().map(|&c| c >= 2).collect();
        (rgb.reshape(&[r, s, 3]), sigma.reshape(&[r, s]), pix_mask)
    }

    /// Training-time rendering of `n_rays` target rays with the configured sampler, and the losses.
    /// `voxel_pts` are the volume positions of voxels seen by some view (DIS's voxel term).
    pub fn render_rays<T: Float>(
        &self,
        ctx: &Ctx<T>,
        maps: &SourceMaps<T>,
        batch: &ViewBatch,
        voxel_pts: &[[f64; 3]],
        rng: &mut SeededRng,
        training: bool,
    ) -> Option<RayOutput<T>> {
        // the ray batch, n_rays without replacement: the target pixels with depth, or every pixel of a view
        // without a depth map (its rays train L_c only)
        let all: Vec<(usize, usize)> = batch
            .targets
            .iter()
            .enumerate()
            .flat_map(|(t, tr)| {
                (0..tr.depth.len())
                    .filter(move |&i| !tr.has_depth || tr.depth[i] > 0.0)
                    .map(move |i| (t, i))
            })
            .collect();
        if all.is_empty() {
            return None;
        }
        let k = self.cfg.n_rays.min(all.len());
        let names = [
            "nerf.ray_origin",
            "nerf.ray_dir",
            "nerf.ray_rgb",
            "nerf.ray_depth",
        ];
        let drawn = ctx.draw(&names, || {
            let picked: Vec<(usize, usize)> = rng
                .choose_distinct(all.len(), k)
                .into_iter()
                .map(|i| all[i])
                .collect();
            let of =
                |f: &dyn Fn(&crate::data::pipeline::TargetRays, usize) -> Vec<f64>| -> Vec<f64> {
                    picked
                        .iter()
                        .flat_map(|&(t, i)| f(&batch.targets[t], i))
                        .collect()
                };
            let wide = |v: [f32; 3]| v.map(|x| x as f64).to_vec();
            vec![
                (vec![k, 3], of(&|tr, _| wide(tr.origin))),
                (vec![k, 3], of(&|tr, i| wide(tr.dirs[i]))),
                (vec![k, 3], of(&|tr, i| wide(tr.rgb[i]))),
                (vec![k], of(&|tr, i| vec![tr.depth[i] as f64])),
            ]
        });
        let xyz = |v: &[f64]| [v[0], v[1], v[2]];
        let rays: Vec<([f64; 3], [f64; 3])> = drawn[0]
            .chunks_exact(3)
            .zip(drawn[1].chunks_exact(3))
            .map(|(o, d)| (xyz(o), xyz(d)))
            .collect();
        let (gt_rgb, gt_depth) = (&drawn[2], &drawn[3]);
        let z = self.sample_depths(ctx, maps, batch, voxel_pts, &rays, training.then_some(rng));
        let gt = RayTargets {
            rgb: gt_rgb,
            depth: gt_depth,
        };
        Some(self.render_at(ctx, maps, batch, &rays, &z, gt))
    }

    /// Renders every ray of target view `t` of `batch` in chunks of `chunk` rays, without gradient and with
    /// deterministic samples (test-time linspace), and scores it (docs/reference.md, "Novel-view testing").
    pub fn render_view<T: Float>(
        &self,
        ctx: &Ctx<T>,
        maps: &SourceMaps<T>,
        batch: &ViewBatch,
        voxel_pts: &[[f64; 3]],
        t: usize,
        chunk: usize,
    ) -> RenderedView {
        let tr = &batch.targets[t];
        let mut rgb = Vec::with_capacity(tr.dirs.len());
        let mut depth = Vec::with_capacity(tr.dirs.len());
        crate::autograd::no_grad(|| {
            for start in (0..tr.dirs.len()).step_by(chunk.max(1)) {
                let end = (start + chunk.max(1)).min(tr.dirs.len());
                let rays: Vec<([f64; 3], [f64; 3])> = (start..end)
                    .map(|i| (tr.origin.map(|x| x as f64), tr.dirs[i].map(|x| x as f64)))
                    .collect();
                let gt_rgb: Vec<f64> = (start..end)
                    .flat_map(|i| tr.rgb[i].map(|x| x as f64))
                    .collect();
                let gt_d: Vec<f64> = (start..end).map(|i| tr.depth[i] as f64).collect();
                let z = self.sample_depths(ctx, maps, batch, voxel_pts, &rays, None);
                let gt = RayTargets {
                    rgb: &gt_rgb,
                    depth: &gt_d,
                };
                let o = self.render_at(ctx, maps, batch, &rays, &z, gt);
                let c = o.rgb.to_f64_vec();
                rgb.extend(c.chunks(3).map(|p| [p[0] as f32, p[1] as f32, p[2] as f32]));
                depth.extend(o.depth.to_f64_vec().iter().map(|&d| d as f32));
            }
        });
        let mse = rgb
            .iter()
            .zip(&tr.rgb)
            .map(|(a, b)| (0..3).map(|k| ((a[k] - b[k]) as f64).powi(2)).sum::<f64>() / 3.0)
            .sum::<f64>()
            / rgb.len().max(1) as f64;
        let known: Vec<(f32, f32)> = depth
            .iter()
            .zip(&tr.depth)
            .filter(|(_, g)| **g > 0.0)
            .map(|(a, b)| (*a, *b))
            .collect();
        let rmse = (known
            .iter()
            .map(|(a, b)| ((a - b) as f64).powi(2))
            .sum::<f64>()
            / known.len().max(1) as f64)
            .sqrt();
        RenderedView {
            grid: tr.grid,
            rgb,
            depth,
            gt_rgb: tr.rgb.clone(),
            gt_depth: tr.depth.clone(),
            psnr: -10.0 * mse.max(1e-12).log10(),
            depth_rmse: rmse,
        }
    }

    /// The sample depths of the configured sampler (R·S): stratified uniform, or DIS (docs/decisions.md, "DIS")
    /// from the
    /// coarse density (computed without gradient, as the reference does) and the voxel proximity; a function of
    /// the parameters through which no gradient flows.
    pub fn sample_depths<T: Float>(
        &self,
        ctx: &Ctx<T>,
        maps: &SourceMaps<T>,
        batch: &ViewBatch,
        voxel_pts: &[[f64; 3]],
        rays: &[([f64; 3], [f64; 3])],
        mut jitter: Option<&mut SeededRng>,
    ) -> Vec<f64> {
        let cfg = &self.cfg;
        let r = rays.len();
        let nu = cfg.n_uniform;
        // test time (no jitter) is deterministic: nothing is drawn
        let z_u = match jitter.as_deref_mut() {
            Some(g) => ctx
                .draw(&["nerf.uniform_depths"], || {
                    vec![(
                        vec![r, nu],
                        stratified_depths(r, nu, cfg.near, cfg.far, Some(g)),
                    )]
                })
                .remove(0),
            None => stratified_depths(r, nu, cfg.near, cfg.far, None),
        };
        match cfg.sampler {
            Sampler::Uniform => z_u,
            Sampler::Dis => {
                // coarse density ρ^m (no gradient) and voxel proximity ρ^v at the uniform samples
                let rho_m: Vec<f64> = crate::autograd::no_grad(|| {
                    let (_, sigma, _) = self.shade(ctx, maps, batch, rays, &z_u);
                    sigma.to_f64_vec()
                });
                let m = cfg.n_importance;
                let u = jitter.map(|g| {
                    ctx.draw(&["nerf.dis_u"], || {
                        vec![(vec![r, m], (0..r * m).map(|_| g.uniform()).collect())]
                    })
                    .remove(0)
                });
                dis::importance_depths(cfg, &rho_m, voxel_pts, rays, &z_u, u.as_deref())
            }
        }
    }

    /// Shades and renders rays at given sample depths `z` (R·S) and computes the masked losses.
    pub fn render_at<T: Float>(
        &self,
        ctx: &Ctx<T>,
        maps: &SourceMaps<T>,
        batch: &ViewBatch,
        rays: &[([f64; 3], [f64; 3])],
        z: &[f64],
        gt: RayTargets,
    ) -> RayOutput<T> {
        let r = rays.len();
        let s = z.len() / r;
        let (rgb, sigma, pix_mask) = self.shade(ctx, maps, batch, rays, z);
        let out = volume_render_floor(&sigma, &rgb, z, self.cfg.depth_weight_floor);
        let need = s / 16;
        let mask: Vec<bool> = (0..r)
            .map(|i| pix_mask[i * s..(i + 1) * s].iter().filter(|&&b| b).count() > need)
            .collect();
        let (rgb_loss, depth_loss) = masked_losses(&out, gt.rgb, gt.depth, &mask);
        RayOutput {
            rgb_loss,
            depth_loss,
            rgb: out.rgb,
            depth: out.depth,
            mask,
            sample_depths: z.to_vec(),
        }
    }
}
