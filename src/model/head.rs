//! The anchor-free head (docs/reference.md, "Head: layers"): shared 3x3x3 convs over the three neck levels,
//! exp(scale·reg) face
//! distances, the FCAF3D/ImVoxelNet target assignment, sigmoid focal loss, centreness-weighted axis-aligned IoU
//! loss, the optional centreness branch, the valid mask, and inference with class-aware axis-aligned NMS.

use crate::config::HeadConfig;
use crate::data::GtBox;
use crate::geometry::Aabb;
use crate::nn::init::prior_bias;
use crate::nn::layers::{Conv, ConvSpec, Init};
use crate::nn::{Ctx, ParamStore};
use crate::tensor::{Float, SeededRng, Tensor};

/// A detected box.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Detection {
    /// Centre.
    pub center: [f64; 3],
    /// Size.
    pub size: [f64; 3],
    /// Score.
    pub score: f64,
    /// Class label.
    pub label: usize,
}

/// Location points of one level: min corners origin − n/2·v + i·v, iz fastest (docs/reference.md,
/// "Head: location points").
pub fn level_points(origin: [f64; 3], n: [usize; 3], v: [f64; 3]) -> Vec<[f64; 3]> {
    crate::model::volume::grid_points(origin, n, v)
}

/// Assignment result per point: label (−1 negative), and for positives the target box corners and centreness.
#[derive(Clone, Debug, PartialEq)]
pub struct Targets {
    /// Class per point (−1 = negative).
    pub labels: Vec<i64>,
    /// Target corners (xmin, ymin, zmin, xmax, ymax, zmax) per point (meaningful for positives).
    pub boxes: Vec<[f64; 6]>,
    /// Centreness target per point.
    pub centerness: Vec<f64>,
}

fn face_distances(p: &[f64; 3], c: &[f64; 3], s: &[f64; 3]) -> [f64; 6] {
    [
        p[0] - (c[0] - s[0] / 2.0),
        (c[0] + s[0] / 2.0) - p[0],
        p[1] - (c[1] - s[1] / 2.0),
        (c[1] + s[1] / 2.0) - p[1],
        p[2] - (c[2] - s[2] / 2.0),
        (c[2] + s[2] / 2.0) - p[2],
    ]
}

/// Centreness sqrt(Π_axis min/max) of face distances.
pub fn centerness_of(d: &[f64; 6]) -> f64 {
    ((d[0].min(d[1]) / d[0].max(d[1]))
        * (d[2].min(d[3]) / d[2].max(d[3]))
        * (d[4].min(d[5]) / d[4].max(d[5])))
    .sqrt()
}

/// The FCAF3D/ImVoxelNet assignment (docs/reference.md, "Head: target assignment") over all points with their level
/// index.
pub fn assign(
    points: &[[f64; 3]],
    levels: &[usize],
    n_levels: usize,
    gt: &[GtBox],
    assign_thr: usize,
    center_thr: usize,
) -> Targets {
    let p_n = points.len();
    let b_n = gt.len();
    if b_n == 0 {
        return Targets {
            labels: vec![-1; p_n],
            boxes: vec![[0.0; 6]; p_n],
            centerness: vec![0.0; p_n],
        };
    }
    // 1-2. face distances and the strict inside test
    let dist: Vec<Vec<[f64; 6]>> = points
        .iter()
        .map(|p| {
            gt.iter()
                .map(|g| face_distances(p, &g.center, &g.size))
                .collect()
        })
        .collect();
    let inside =
        |pi: usize, b: usize| dist[pi][b].iter().fold(f64::INFINITY, |a, &x| a.min(x)) > 0.0;
    // 3. level selection per box
    let best_level: Vec<usize> = (0..b_n)
        .map(|b| {
            let mut counts = vec![0usize; n_levels];
            for pi in 0..p_n {
                if inside(pi, b) {
                    counts[levels[pi]] += 1;
                }
            }
            match (0..n_levels).find(|&l| counts[l] < assign_thr) {
                Some(f) => f.saturating_sub(1),
                None => n_levels - 1,
            }
        })
        .collect();
    // 4. top-k by centreness: keep ctr > the (k+1)-th largest
    let mut ctr = vec![vec![-1.0f64; b_n]; p_n];
    for pi in 0..p_n {
        for b in 0..b_n {
            if inside(pi, b) && levels[pi] == best_level[b] {
                ctr[pi][b] = centerness_of(&dist[pi][b]);
            }
        }
    }
    let thresh: Vec<f64> = (0..b_n)
        .map(|b| {
            let mut col: Vec<f64> = (0..p_n).map(|pi| ctr[pi][b]).collect();
            col.sort_by(|x, y| y.partial_cmp(x).unwrap());
            if col.len() > center_thr {
                col[center_thr]
            } else {
                -1.0
            }
        })
        .collect();
    // 5. resolve by the smallest volume (first index on ties)
    let mut labels = vec![-1i64; p_n];
    let mut boxes = vec![[0.0; 6]; p_n];
    let mut centerness = vec![0.0; p_n];
    for pi in 0..p_n {
        let mut best = (1e8, usize::MAX);
        for b in 0..b_n {
            if inside(pi, b) && levels[pi] == best_level[b] && ctr[pi][b] > thresh[b] {
                let vol = gt[b].size[0] * gt[b].size[1] * gt[b].size[2];
                if vol < best.0 {
                    best = (vol, b);
                }
            }
        }
        if best.1 != usize::MAX {
            let b = best.1;
            labels[pi] = gt[b].label as i64;
            let d = dist[pi][b];
            let p = points[pi];
            boxes[pi] = [
                p[0] - d[0],
                p[1] - d[2],
                p[2] - d[4],
                p[0] + d[1],
                p[1] + d[3],
                p[2] + d[5],
            ];
            centerness[pi] = centerness_of(&d);
        }
    }
    Targets {
        labels,
        boxes,
        centerness,
    }
}

/// Reference §2.5: the level-0 valid-view count resized to `size` by trilinear interpolation
/// (align_corners = False), rounded half to even, then cast to bool.
pub fn level_valid_mask(count: &[u32], n0: [usize; 3], size: [usize; 3]) -> Vec<bool> {
    let t = Tensor::<f64>::from_vec(
        count.iter().map(|&c| c as f64).collect(),
        &[1, 1, n0[0], n0[1], n0[2]],
    );
    let r = if size == n0 {
        t
    } else {
        t.resize_trilinear(size)
    };
    r.data()
        .iter()
        .map(|v| v.round_ties_even() != 0.0)
        .collect()
}

/// Sigmoid focal loss summed over elements (mmdet form, γ, α): for target 1, α(1-q)^γ·softplus(-x); for 0,
/// (1-α)q^γ·softplus(x), with q = sigmoid(x). `targets` has the logits' shape (0/1).
pub fn focal_loss_sum<T: Float>(
    logits: &Tensor<T>,
    targets: &Tensor<T>,
    gamma: f64,
    alpha: f64,
) -> Tensor<T> {
    let q = logits.sigmoid();
    let one_minus_q = q.neg().add_scalar(1.0);
    // γ = 2 (the reference) as a product: powf is the slowest op of the loss
    let pow = |t: &Tensor<T>| {
        if gamma == 2.0 {
            t.mul(t)
        } else {
            t.powf(gamma)
        }
    };
    let pos = pow(&one_minus_q)
        .mul(&logits.neg().softplus())
        .mul_scalar(alpha);
    let neg = pow(&q).mul(&logits.softplus()).mul_scalar(1.0 - alpha);
    let t1 = targets;
    let t0 = targets.neg().add_scalar(1.0);
    pos.mul(t1).add(&neg.mul(&t0)).sum_all()
}

/// Axis-aligned IoU of corner boxes (P, 6) vs (P, 6), overlap / max(union, 1e-6) (docs/reference.md, "Head: losses").
pub fn aligned_iou<T: Float>(a: &Tensor<T>, b: &Tensor<T>) -> Tensor<T> {
    let lo = |t: &Tensor<T>| t.narrow(1, 0, 3);
    let hi = |t: &Tensor<T>| t.narrow(1, 3, 3);
    let ov = hi(a).minimum(&hi(b)).sub(&lo(a).maximum(&lo(b))).relu(); // (P, 3)
    let prod = |t: &Tensor<T>| {
        t.narrow(1, 0, 1)
            .mul(&t.narrow(1, 1, 1))
            .mul(&t.narrow(1, 2, 1))
            .reshape(&[t.dim(0)])
    };
    let inter = prod(&ov);
    let va = prod(&hi(a).sub(&lo(a)));
    let vb = prod(&hi(b).sub(&lo(b)));
    let union = va.add(&vb).sub(&inter);
    inter.div(&union.maximum(&Tensor::scalar(T::from_f64(1e-6))))
}

/// Class-aware greedy axis-aligned NMS (docs/reference.md, "Head: inference", step 4): repeatedly keep the highest
/// score and drop
/// same-class boxes with IoU > `thr` (IoU without eps). Returns kept indices in selection order.
pub fn nms(boxes: &[Aabb], scores: &[f64], labels: &[usize], thr: f64) -> Vec<usize> {
    let mut order: Vec<usize> = (0..boxes.len()).collect();
    // ascending stable sort, take from the back (the reference's argsort + last)
    order.sort_by(|&i, &j| {
        scores[i]
            .partial_cmp(&scores[j])
            .unwrap_or(std::cmp::Ordering::Equal)
    });
    let mut keep = Vec::new();
    while let Some(i) = order.pop() {
        keep.push(i);
        order.retain(|&j| {
            if labels[j] != labels[i] {
                return true;
            }
            let inter = boxes[i].intersection_volume(&boxes[j]);
            let iou = inter / (boxes[i].volume() + boxes[j].volume() - inter);
            iou <= thr
        });
    }
    keep
}

/// The head's layers and settings.
#[derive(Clone, Debug)]
pub struct Head {
    /// Settings.
    pub cfg: HeadConfig,
    center: Option<Conv>,
    reg: Conv,
    cls: Conv,
    prefix: String,
    n_levels: usize,
}

/// Raw per-level outputs, flattened to (N_l, C).
pub struct LevelOut<T: Float> {
    /// Centre logits (N_l, 1), if the branch exists.
    pub center: Option<Tensor<T>>,
    /// Face distances (N_l, 6), positive.
    pub dist: Tensor<T>,
    /// Class logits (N_l, classes).
    pub cls: Tensor<T>,
    /// Level size.
    pub size: [usize; 3],
}

impl Head {
    /// Registers the head under `prefix` for `c`-channel neck outputs.
    pub fn new<T: Float>(
        store: &mut ParamStore<T>,
        rng: &mut SeededRng,
        prefix: &str,
        c: usize,
        cfg: &HeadConfig,
    ) -> Self {
        let center = cfg.centerness.then(|| {
            Conv::new(
                store,
                rng,
                &format!("{prefix}.conv_center"),
                ConvSpec {
                    rank: 3,
                    cin: c,
                    cout: 1,
                    k: 3,
                    pad: 1,
                    init: Init::Normal(0.01, 0.0),
                    ..ConvSpec::default()
                },
            )
        });
        let reg = Conv::new(
            store,
            rng,
            &format!("{prefix}.conv_reg"),
            ConvSpec {
                rank: 3,
                cin: c,
                cout: 6,
                k: 3,
                pad: 1,
                init: Init::Normal(0.01, 0.0),
                ..ConvSpec::default()
            },
        );
        let cls = Conv::new(
            store,
            rng,
            &format!("{prefix}.conv_cls"),
            ConvSpec {
                rank: 3,
                cin: c,
                cout: cfg.n_classes,
                k: 3,
                pad: 1,
                bias: true,
                init: Init::Normal(0.01, prior_bias(0.01)),
                ..ConvSpec::default()
            },
        );
        for l in 0..3 {
            store.param(
                &format!("{prefix}.scales.{l}.scale"),
                Tensor::ones(&[]),
                true,
            );
        }
        Self {
            cfg: cfg.clone(),
            center,
            reg,
            cls,
            prefix: prefix.to_string(),
            n_levels: 3,
        }
    }

    /// Per-level outputs from the neck's levels (each (1, C, X, Y, Z)).
    pub fn forward<T: Float>(&self, ctx: &Ctx<T>, feats: &[Tensor<T>]) -> Vec<LevelOut<T>> {
        feats
            .iter()
            .enumerate()
            .map(|(l, x)| {
                let size = [x.dim(2), x.dim(3), x.dim(4)];
                let n: usize = size.iter().product();
                let flat = |t: Tensor<T>| {
                    let c = t.dim(1);
                    t.reshape(&[c, n]).transpose(0, 1)
                };
                let scale = ctx.p(&format!("{}.scales.{l}.scale", self.prefix));
                let dist = flat(self.reg.forward(ctx, x).mul(&scale).exp());
                LevelOut {
                    center: self.center.as_ref().map(|c| flat(c.forward(ctx, x))),
                    dist,
                    cls: flat(self.cls.forward(ctx, x)),
                    size,
                }
            })
            .collect()
    }

    /// Level voxel sizes v_l = v0·2^l and points.
    pub fn points(
        &self,
        outs_sizes: &[[usize; 3]],
        origin: [f64; 3],
        v0: [f64; 3],
    ) -> (Vec<[f64; 3]>, Vec<usize>) {
        let mut pts = Vec::new();
        let mut lv = Vec::new();
        for (l, s) in outs_sizes.iter().enumerate() {
            let f = (1u32 << l) as f64;
            let p = level_points(origin, *s, [v0[0] * f, v0[1] * f, v0[2] * f]);
            lv.extend(std::iter::repeat_n(l, p.len()));
            pts.extend(p);
        }
        (pts, lv)
    }

    /// The head losses (docs/reference.md, "Head: losses"): ("cls_loss", "bbox_loss"[, "center_loss"]).
    pub fn loss<T: Float>(
        &self,
        outs: &[LevelOut<T>],
        count: &[u32],
        origin: [f64; 3],
        v0: [f64; 3],
        gt: &[GtBox],
    ) -> Vec<(String, Tensor<T>)> {
        let sizes: Vec<[usize; 3]> = outs.iter().map(|o| o.size).collect();
        let (pts, lv) = self.points(&sizes, origin, v0);
        let t = assign(
            &pts,
            &lv,
            self.n_levels,
            gt,
            self.cfg.pts_assign_threshold,
            self.cfg.pts_center_threshold,
        );
        let mut valid = Vec::new();
        for s in &sizes {
            valid.extend(level_valid_mask(count, sizes[0], *s));
        }
        let cls = Tensor::concat(&outs.iter().map(|o| o.cls.clone()).collect::<Vec<_>>(), 0);
        let dist = Tensor::concat(&outs.iter().map(|o| o.dist.clone()).collect::<Vec<_>>(), 0);
        let nc = self.cfg.n_classes;
        let valid_idx: Vec<usize> = (0..pts.len()).filter(|&i| valid[i]).collect();
        let pos_idx: Vec<usize> = (0..pts.len())
            .filter(|&i| valid[i] && t.labels[i] >= 0)
            .collect();
        let n_pos = (pos_idx.len() as f64).max(1.0);
        let eps = f32::EPSILON as f64;
        let zero = || Tensor::<T>::zeros(&[]);
        let cls_loss = if valid_idx.is_empty() {
            zero().add(&cls.sum_all().mul_scalar(0.0))
        } else {
            let logits = cls.index_select(0, &valid_idx);
            let mut tg = vec![T::zero(); valid_idx.len() * nc];
            for (r, &i) in valid_idx.iter().enumerate() {
                if t.labels[i] >= 0 {
                    tg[r * nc + t.labels[i] as usize] = T::one();
                }
            }
            focal_loss_sum(
                &logits,
                &Tensor::from_vec(tg, &[valid_idx.len(), nc]),
                2.0,
                0.25,
            )
            .mul_scalar(1.0 / (n_pos + eps))
        };
        let mut losses = vec![("cls_loss".to_string(), cls_loss)];
        let (bbox_loss, center_loss) = if pos_idx.is_empty() {
            (
                dist.sum_all().mul_scalar(0.0),
                outs[0].center.as_ref().map(|c| c.sum_all().mul_scalar(0.0)),
            )
        } else {
            let d = dist.index_select(0, &pos_idx); // (P, 6)
            let pp: Vec<f64> = pos_idx.iter().flat_map(|&i| pts[i]).collect();
            let p = Tensor::<T>::from_f64s(&pp, &[pos_idx.len(), 3]);
            let sel = |k: usize| d.narrow(1, k, 1);
            let pred = Tensor::concat(
                &[
                    p.narrow(1, 0, 1).sub(&sel(0)),
                    p.narrow(1, 1, 1).sub(&sel(2)),
                    p.narrow(1, 2, 1).sub(&sel(4)),
                    p.narrow(1, 0, 1).add(&sel(1)),
                    p.narrow(1, 1, 1).add(&sel(3)),
                    p.narrow(1, 2, 1).add(&sel(5)),
                ],
                1,
            );
            let tb: Vec<f64> = pos_idx.iter().flat_map(|&i| t.boxes[i]).collect();
            let tgt = Tensor::<T>::from_f64s(&tb, &[pos_idx.len(), 6]);
            let cw: Vec<f64> = pos_idx.iter().map(|&i| t.centerness[i]).collect();
            let wsum: f64 = cw.iter().sum();
            let w = Tensor::<T>::from_f64s(&cw, &[pos_idx.len()]);
            let iou = aligned_iou(&pred, &tgt);
            let bbox = if wsum > 0.0 {
                iou.neg()
                    .add_scalar(1.0)
                    .mul(&w)
                    .sum_all()
                    .mul_scalar(1.0 / (wsum + eps))
            } else {
                iou.sum_all().mul_scalar(0.0)
            };
            let center = outs[0].center.as_ref().map(|_| {
                let c = Tensor::concat(
                    &outs
                        .iter()
                        .map(|o| o.center.clone().unwrap())
                        .collect::<Vec<_>>(),
                    0,
                )
                .index_select(0, &pos_idx)
                .reshape(&[pos_idx.len()]);
                // BCE with logits: softplus(x) - x·t
                c.softplus()
                    .sub(&c.mul(&w))
                    .sum_all()
                    .mul_scalar(1.0 / (n_pos + eps))
            });
            (bbox, center)
        };
        if let Some(c) = center_loss {
            losses.push(("center_loss".to_string(), c));
        }
        losses.push(("bbox_loss".to_string(), bbox_loss));
        losses
    }

    /// Inference (docs/reference.md, "Head: inference"): scores, per-level top `nms_pre`, decode, score threshold,
    /// class-aware NMS.
    pub fn predict<T: Float>(
        &self,
        outs: &[LevelOut<T>],
        count: &[u32],
        origin: [f64; 3],
        v0: [f64; 3],
    ) -> Vec<Detection> {
        let sizes: Vec<[usize; 3]> = outs.iter().map(|o| o.size).collect();
        let (pts, _) = self.points(&sizes, origin, v0);
        let nc = self.cfg.n_classes;
        let mut cand: Vec<(Aabb, f64, usize)> = Vec::new();
        let mut off = 0;
        for o in outs {
            let n = o.cls.dim(0);
            let valid = level_valid_mask(count, sizes[0], o.size);
            let cls = o.cls.data();
            let cen = o.center.as_ref().map(|c| c.data().to_vec());
            let dist = o.dist.data();
            let mut scored: Vec<(f64, usize, usize)> = (0..n)
                .map(|i| {
                    let cs = cen
                        .as_ref()
                        .map_or(1.0, |c| crate::ops::elementwise::sigmoid(c[i].as_f64()));
                    let m = if valid[i] { 1.0 } else { 0.0 };
                    let (mut best, mut bl) = (f64::NEG_INFINITY, 0);
                    for k in 0..nc {
                        let s = crate::ops::elementwise::sigmoid(cls[i * nc + k].as_f64()) * cs * m;
                        if s > best {
                            best = s;
                            bl = k;
                        }
                    }
                    (best, bl, i)
                })
                .collect();
            if n > self.cfg.nms_pre {
                scored.sort_by(|a, b| b.0.partial_cmp(&a.0).unwrap().then(a.2.cmp(&b.2)));
                scored.truncate(self.cfg.nms_pre);
            }
            for (s, l, i) in scored {
                if s > self.cfg.score_thr {
                    let p = pts[off + i];
                    let d: Vec<f64> = (0..6).map(|k| dist[i * 6 + k].as_f64()).collect();
                    cand.push((
                        Aabb {
                            min: [p[0] - d[0], p[1] - d[2], p[2] - d[4]],
                            max: [p[0] + d[1], p[1] + d[3], p[2] + d[5]],
                        },
                        s,
                        l,
                    ));
                }
            }
            off += n;
        }
        let boxes: Vec<Aabb> = cand.iter().map(|c| c.0).collect();
        let scores: Vec<f64> = cand.iter().map(|c| c.1).collect();
        let labels: Vec<usize> = cand.iter().map(|c| c.2).collect();
        nms(&boxes, &scores, &labels, self.cfg.iou_thr)
            .into_iter()
            .map(|i| Detection {
                center: boxes[i].center(),
                size: boxes[i].size(),
                score: scores[i],
                label: labels[i],
            })
            .collect()
    }
}
