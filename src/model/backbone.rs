//! ResNet 18/34/50/101 with torchvision structure and parameter names (`backbone.conv1.weight`,
//! `backbone.layer1.0.bn1.running_mean`, ...), a channel `width` multiplier for tiny configs, frozen early
//! stages, and every BN in eval mode with frozen affine (docs/reference.md, "Backbone"; `norm_eval = false` trains
//! the BN of
//! unfrozen stages instead, for training from scratch).

use crate::config::BackboneConfig;
use crate::nn::layers::{BatchNorm, Conv, ConvSpec};
use crate::nn::{Ctx, ParamStore};
use crate::tensor::{Float, SeededRng, Tensor};

#[derive(Clone, Debug)]
struct Block {
    convs: Vec<(Conv, BatchNorm)>,
    down: Option<(Conv, BatchNorm)>,
}

/// A ResNet feature extractor returning C2..C5.
#[derive(Clone, Debug)]
pub struct ResNet {
    stem: (Conv, BatchNorm),
    layers: Vec<Vec<Block>>,
    /// Channels of C2..C5.
    pub out_channels: [usize; 4],
}

fn scaled(c: usize, w: f64) -> usize {
    ((c as f64 * w).round() as usize).max(1)
}

impl ResNet {
    /// Registers a ResNet under `prefix` (e.g. "backbone").
    pub fn new<T: Float>(
        store: &mut ParamStore<T>,
        rng: &mut SeededRng,
        prefix: &str,
        cfg: &BackboneConfig,
    ) -> Self {
        let (bottleneck, blocks) = match cfg.depth {
            18 => (false, [2, 2, 2, 2]),
            34 => (false, [3, 4, 6, 3]),
            50 => (true, [3, 4, 6, 3]),
            _ => (true, [3, 4, 23, 3]),
        };
        let exp = if bottleneck { 4 } else { 1 };
        let w = cfg.width;
        let stem_c = scaled(64, w);
        // mmdet's `_freeze_stages`: stage 0 is the stem, stage k the k-th layer; frozen_stages = N freezes 0..=N
        let frozen = |stage: usize| (stage as i64) <= cfg.frozen_stages;
        // reference: every BN in eval mode with frozen affine (norm_eval); from scratch, BN of trainable stages
        // may use batch statistics over the views and learn its affine instead
        let bn = |store: &mut ParamStore<T>, name: &str, c: usize, stage: usize| {
            let learn = !cfg.norm_eval && !frozen(stage);
            BatchNorm::new(store, name, c, learn, !learn)
        };
        let stem = (
            Conv::new(
                store,
                rng,
                &format!("{prefix}.conv1"),
                ConvSpec {
                    cin: 3,
                    cout: stem_c,
                    k: 7,
                    stride: 2,
                    pad: 3,
                    trainable: !frozen(0),
                    ..ConvSpec::default()
                },
            ),
            bn(store, &format!("{prefix}.bn1"), stem_c, 0),
        );
        let mut inplanes = stem_c;
        let mut layers = Vec::new();
        let mut out_channels = [0; 4];
        for (li, &nb) in blocks.iter().enumerate() {
            let planes = scaled(64 << li, w);
            let trainable = !frozen(li + 1);
            let mut layer = Vec::new();
            for bi in 0..nb {
                let stride = if bi == 0 && li > 0 { 2 } else { 1 };
                let p = format!("{prefix}.layer{}.{bi}", li + 1);
                // (cin, cout, kernel, stride) of conv1.., torchvision's BasicBlock / Bottleneck (stride on the 3x3)
                let specs: Vec<(usize, usize, usize, usize)> = if bottleneck {
                    vec![
                        (inplanes, planes, 1, 1),
                        (planes, planes, 3, stride),
                        (planes, planes * exp, 1, 1),
                    ]
                } else {
                    vec![(inplanes, planes, 3, stride), (planes, planes, 3, 1)]
                };
                let convs = specs
                    .into_iter()
                    .enumerate()
                    .map(|(i, (a, b, k, s))| {
                        let conv = Conv::new(
                            store,
                            rng,
                            &format!("{p}.conv{}", i + 1),
                            ConvSpec {
                                cin: a,
                                cout: b,
                                k,
                                stride: s,
                                pad: k / 2,
                                trainable,
                                ..ConvSpec::default()
                            },
                        );
                        (conv, bn(store, &format!("{p}.bn{}", i + 1), b, li + 1))
                    })
                    .collect();
                let down = (stride != 1 || inplanes != planes * exp).then(|| {
                    (
                        Conv::new(
                            store,
                            rng,
                            &format!("{p}.downsample.0"),
                            ConvSpec {
                                cin: inplanes,
                                cout: planes * exp,
                                k: 1,
                                stride,
                                trainable,
                                ..ConvSpec::default()
                            },
                        ),
                        bn(store, &format!("{p}.downsample.1"), planes * exp, li + 1),
                    )
                });
                layer.push(Block { convs, down });
                inplanes = planes * exp;
            }
            out_channels[li] = inplanes;
            layers.push(layer);
        }
        Self {
            stem,
            layers,
            out_channels,
        }
    }

    /// C2..C5 of a batch of images (N, 3, H, W).
    pub fn forward<T: Float>(&self, ctx: &Ctx<T>, x: &Tensor<T>) -> Vec<Tensor<T>> {
        let (conv, bn) = &self.stem;
        let mut h = conv.forward_bn(ctx, x, bn, true).max_pool2d(3, 2, 1);
        let mut outs = Vec::new();
        for layer in &self.layers {
            for b in layer {
                let mut y = h.clone();
                let last = b.convs.len() - 1;
                for (i, (c, n)) in b.convs.iter().enumerate() {
                    y = c.forward_bn(ctx, &y, n, i < last);
                }
                let id = match &b.down {
                    Some((c, n)) => c.forward_bn(ctx, &h, n, false),
                    None => h.clone(),
                };
                h = y.add_relu(&id);
            }
            outs.push(h.clone());
        }
        outs
    }
}
