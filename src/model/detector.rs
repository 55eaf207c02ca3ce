//! The detector: images → ResNet → FPN (P2) → voxel volume (mean or PEOM fusion) → 3D neck → head. Training
//! mode returns the named losses, eval mode the boxes. Runs in f32 or f64.

use std::sync::Arc;

use crate::config::Config;
use crate::data::pipeline::ViewBatch;
use crate::model::backbone::ResNet;
use crate::model::fpn::Fpn;
use crate::model::head::{Detection, Head};
use crate::model::neck3d::Neck3d;
use crate::model::nerf::NerfBranch;
use crate::model::volume::{Volume, VolumeOut};
use crate::nn::{Ctx, ParamStore};
use crate::tensor::{Float, SeededRng, Tensor};

/// P2 from C2..C5, cropped to (floor(h/4), floor(w/4)) of the unpadded image `hw` (docs/reference.md, "FPN").
fn cropped_p2<T: Float>(fpn: &Fpn, ctx: &Ctx<T>, c: &[Tensor<T>], hw: (usize, usize)) -> Tensor<T> {
    let p2 = fpn.forward_p2(ctx, c);
    let (hf, wf) = (hw.0 / 4, hw.1 / 4);
    let p2 = if p2.dim(2) > hf {
        p2.narrow(2, 0, hf)
    } else {
        p2
    };
    if p2.dim(3) > wf {
        p2.narrow(3, 0, wf)
    } else {
        p2
    }
}

/// The model's modules (parameters live in a [`ParamStore`]).
#[derive(Clone, Debug)]
pub struct Detector {
    /// Its configuration.
    pub cfg: Config,
    backbone: ResNet,
    fpn: Fpn,
    /// Volume builder (PEOM parameters).
    pub volume: Volume,
    neck: Neck3d,
    /// Detection head.
    pub head: Head,
    /// NeRF branch, when configured.
    pub nerf: Option<NerfBranch>,
}

/// What a forward pass returns.
pub struct Output<T: Float> {
    /// Named losses (training mode).
    pub losses: Vec<(String, Tensor<T>)>,
    /// Detections (eval mode).
    pub detections: Vec<Detection>,
    /// Named intermediate tensors (for traces and tests).
    pub intermediates: Vec<(String, Tensor<T>)>,
}

impl<T: Float> Output<T> {
    /// The sum of all losses (Eq. 23 restricted to the terms present).
    pub fn total_loss(&self) -> Tensor<T> {
        let mut it = self.losses.iter();
        let first = it.next().expect("no losses").1.clone();
        it.fold(first, |a, (_, l)| a.add(l))
    }
    /// A loss by name.
    pub fn loss(&self, name: &str) -> Option<&Tensor<T>> {
        self.losses.iter().find(|(n, _)| n == name).map(|(_, t)| t)
    }
}

impl Detector {
    /// Builds the modules and registers freshly initialised parameters (seeded).
    pub fn new<T: Float>(cfg: &Config, seed: u64) -> (Self, ParamStore<T>) {
        let mut store = ParamStore::new();
        let mut rng = SeededRng::new(seed);
        let backbone = ResNet::new(&mut store, &mut rng, "backbone", &cfg.backbone);
        let fpn = Fpn::new(
            &mut store,
            &mut rng,
            "neck",
            backbone.out_channels,
            cfg.fpn.out_channels,
        );
        // PEOM draws from a stream of its own, so that rows with and without it (`go-n3rdet ablate`) start
        // with the same backbone, FPN, neck and head
        let volume = Volume::new(
            &mut store,
            &mut SeededRng::new(seed ^ 0x5045_4f4d),
            "volume",
            cfg.fpn.out_channels,
            &cfg.volume,
        );
        let neck = Neck3d::new(
            &mut store,
            &mut rng,
            "neck_3d",
            cfg.fpn.out_channels,
            cfg.neck.out_channels,
        );
        let head = Head::new(
            &mut store,
            &mut rng,
            "bbox_head",
            cfg.neck.out_channels,
            &cfg.head,
        );
        let nerf = cfg
            .nerf
            .as_ref()
            .map(|n| NerfBranch::new(&mut store, &mut rng, cfg.fpn.out_channels, n));
        (
            Self {
                cfg: cfg.clone(),
                backbone,
                fpn,
                volume,
                neck,
                head,
                nerf,
            },
            store,
        )
    }

    /// Loads ImageNet backbone weights from a safetensors file with torchvision names (`conv1.weight`,
    /// `layer1.0.bn1.running_mean`, ...; `fc.*` is ignored). Missing, unexpected and mis-shaped tensors are
    /// reported together.
    pub fn load_backbone_weights<T: Float>(
        store: &mut ParamStore<T>,
        path: &std::path::Path,
    ) -> crate::error::Result<usize> {
        crate::nn::weights::load_prefixed(store, path, "backbone.", &["fc."])
    }

    /// Renders NeRF target view `t` of `batch` (prepared with target views) without gradient: `None` when the
    /// model has no NeRF branch or the batch no such target.
    pub fn render_target<T: Float>(
        &self,
        store: &ParamStore<T>,
        batch: &ViewBatch,
        t: usize,
    ) -> Option<crate::model::nerf::RenderedView> {
        let nb = self.nerf.as_ref()?;
        if t >= batch.targets.len() {
            return None;
        }
        crate::autograd::no_grad(|| {
            let ctx = Ctx::new(store, false);
            let feat = self.features(&ctx, batch);
            let vol = self.volume(&ctx, &feat, batch);
            let maps = nb.source_maps(&ctx, &feat, batch);
            let seen = vol.seen_positions();
            Some(nb.render_view(&ctx, &maps, batch, &seen, t, 1024))
        })
    }

    /// P2 features cropped to (floor(h/4), floor(w/4)) of the unpadded image (docs/reference.md, "FPN").
    pub fn features<T: Float>(&self, ctx: &Ctx<T>, batch: &ViewBatch) -> Tensor<T> {
        self.features_with_levels(ctx, batch).0
    }

    /// P2 (cropped) and the backbone's C2..C5. With `backbone.recompute` and gradients enabled, the views run
    /// one at a time through [`crate::autograd::recompute`] (docs/decisions.md, "Memory and time at paper scale")
    /// and C2..C5 are not returned (they are
    /// not kept).
    pub fn features_with_levels<T: Float>(
        &self,
        ctx: &Ctx<T>,
        batch: &ViewBatch,
    ) -> (Tensor<T>, Vec<Tensor<T>>) {
        let imgs = batch.images.cast::<T>();
        if self.cfg.backbone.recompute && crate::autograd::is_grad_enabled() {
            return (
                self.features_recomputed(ctx, &imgs, batch.image_hw),
                Vec::new(),
            );
        }
        let c = self.backbone.forward(ctx, &imgs);
        let p2 = cropped_p2(&self.fpn, ctx, &c, batch.image_hw);
        (p2, c)
    }

    /// P2 of every view, each view's backbone + FPN checkpointed: only P2 is kept, and backward recomputes
    /// one view's activations at a time. The backbone and FPN tensors are the checkpoint's inputs, so their
    /// gradients flow as usual.
    fn features_recomputed<T: Float>(
        &self,
        ctx: &Ctx<T>,
        imgs: &Tensor<T>,
        hw: (usize, usize),
    ) -> Tensor<T> {
        let names: Vec<String> = ctx
            .store
            .entries()
            .iter()
            .filter(|e| e.name.starts_with("backbone.") || e.name.starts_with("neck."))
            .map(|e| e.name.clone())
            .collect();
        let params: Vec<Tensor<T>> = names.iter().map(|n| ctx.p(n)).collect();
        let shared = Arc::new((
            self.backbone.clone(),
            self.fpn.clone(),
            ctx.store.clone(),
            names,
        ));
        let training = ctx.training;
        let views: Vec<Tensor<T>> = (0..imgs.dim(0))
            .map(|v| {
                let mut inputs = vec![imgs.narrow(0, v, 1)];
                inputs.extend(params.iter().cloned());
                let shared = shared.clone();
                crate::autograd::recompute(&inputs, move |x| {
                    let (backbone, fpn, store, names) = &*shared;
                    let mut store = store.clone();
                    for (n, t) in names.iter().zip(&x[1..]) {
                        store.set_tracked(n, t.clone());
                    }
                    let ctx = Ctx::new(&store, training);
                    cropped_p2(fpn, &ctx, &backbone.forward(&ctx, &x[0]), hw)
                })
            })
            .collect();
        Tensor::concat(&views, 0)
    }

    /// The fused volume.
    pub fn volume<T: Float>(
        &self,
        ctx: &Ctx<T>,
        feat: &Tensor<T>,
        batch: &ViewBatch,
    ) -> VolumeOut<T> {
        self.volume.forward(ctx, feat, &batch.cameras, batch.origin)
    }

    /// A forward pass over one scene: losses when `ctx.training`, detections otherwise (eval runs without
    /// recording a graph, so no activation is kept).
    pub fn forward<T: Float>(&self, ctx: &Ctx<T>, batch: &ViewBatch) -> Output<T> {
        let _no_grad = (!ctx.training).then(crate::autograd::NoGradGuard::new);
        let (feat, cs) = self.features_with_levels(ctx, batch);
        let vol = self.volume(ctx, &feat, batch);
        let mut nerf_losses: Vec<(String, Tensor<T>)> = Vec::new();
        let mut nerf_acts: Vec<(String, Tensor<T>)> = Vec::new();
        let features = match &self.nerf {
            None => vol.features.clone(),
            Some(nb) => {
                // `detach_features`: the branch's losses do not reach the backbone and FPN
                let nerf_feat = if nb.cfg.detach_features {
                    feat.detach()
                } else {
                    feat.clone()
                };
                let maps = nb.source_maps(ctx, &nerf_feat, batch);
                // `offset_gradient = false`: the branch sees PEOM's positions and pixels as constants
                let constant;
                let nerf_vol = if nb.cfg.offset_gradient {
                    &vol
                } else {
                    constant = vol.with_constant_positions();
                    &constant
                };
                let op = nb.voxel_opacity(ctx, &maps, nerf_vol, batch);
                let [nx, ny, nz] = self.cfg.volume.n_voxels;
                nerf_acts.push(("nerf.voxel_opacity".into(), op.opacity.clone()));
                if let Some(c) = op.consistency {
                    nerf_losses.push(("opacity_loss".into(), c.mul_scalar(nb.cfg.oom_loss_weight)));
                }
                if ctx.training {
                    let seen = nerf_vol.seen_positions();
                    let mut rng = SeededRng::new(batch.seed ^ 0x4e45_5246);
                    if let Some(ro) = nb.render_rays(ctx, &maps, batch, &seen, &mut rng, true) {
                        nerf_acts.push(("nerf.ray_rgb".into(), ro.rgb.clone()));
                        nerf_acts.push(("nerf.ray_depth".into(), ro.depth.clone()));
                        let (r, z) = (ro.mask.len(), &ro.sample_depths);
                        let z = Tensor::from_f64s(z, &[r, z.len() / r.max(1)]);
                        nerf_acts.push(("nerf.sample_depths".into(), z));
                        nerf_losses.insert(0, ("nvs_loss".into(), ro.rgb_loss));
                        if nb.cfg.depth_loss {
                            nerf_losses.insert(1, ("depth_loss".into(), ro.depth_loss));
                        }
                    }
                }
                if nb.cfg.opacity_scaling {
                    let gate = nb.gate(&op.opacity, ctx.step);
                    vol.features.mul(&gate.reshape(&[1, nx, ny, nz]))
                } else {
                    vol.features.clone()
                }
            }
        };
        let x = features.unsqueeze(0);
        let levels = self.neck.forward(ctx, &x);
        let outs = self.head.forward(ctx, &levels);
        let mut intermediates: Vec<(String, Tensor<T>)> = cs
            .iter()
            .enumerate()
            .map(|(i, c)| (format!("backbone.c{}", i + 2), c.clone()))
            .collect();
        intermediates.push(("neck.p2".to_string(), feat.clone()));
        if let Some(off) = &vol.offsets {
            intermediates.push(("volume.peom.offsets".to_string(), off.clone()));
        }
        intermediates.push(("volume.positions".to_string(), vol.positions.clone()));
        intermediates.push(("volume.features".to_string(), vol.features.clone()));
        intermediates.extend(nerf_acts);
        for (i, l) in levels.iter().enumerate() {
            intermediates.push((format!("neck_3d.out{i}"), l.clone()));
        }
        for (i, o) in outs.iter().enumerate() {
            intermediates.push((format!("bbox_head.level{i}.cls"), o.cls.clone()));
            intermediates.push((format!("bbox_head.level{i}.dist"), o.dist.clone()));
            if let Some(c) = &o.center {
                intermediates.push((format!("bbox_head.level{i}.center"), c.clone()));
            }
        }
        let v0 = self.cfg.volume.voxel_size;
        if ctx.training {
            let mut losses = self
                .head
                .loss(&outs, &vol.count, batch.origin, v0, &batch.boxes);
            losses.extend(nerf_losses);
            Output {
                losses,
                detections: Vec::new(),
                intermediates,
            }
        } else {
            let detections = self.head.predict(&outs, &vol.count, batch.origin, v0);
            Output {
                losses: Vec::new(),
                detections,
                intermediates,
            }
        }
    }
}
