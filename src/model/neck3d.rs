//! IndoorImVoxelNeck (docs/reference.md, "3D neck"): three ResModule down levels (strides 1, 2, 2, channels C, 2C,
//! 4C),
//! transposed-conv up blocks with skip sums, and a 3x3x3 output block per level; returns [O0, O1, O2], finest
//! first. Names follow the reference (`down_layer_0.0.conv0.conv.weight`, `up_block_2.0.weight`, ...).

use crate::nn::layers::{BatchNorm, Conv, ConvSpec, ConvT3, Init};
use crate::nn::{Ctx, ParamStore};
use crate::tensor::{Float, SeededRng, Tensor};

#[derive(Clone, Debug)]
struct ResModule {
    conv0: (Conv, BatchNorm),
    conv1: (Conv, BatchNorm),
    down: Option<(Conv, BatchNorm)>,
}

#[derive(Clone, Debug)]
struct UpBlock {
    convt: ConvT3,
    bn0: BatchNorm,
    conv: Conv,
    bn1: BatchNorm,
}

/// The 3D neck.
#[derive(Clone, Debug)]
pub struct Neck3d {
    down: Vec<ResModule>,
    up: Vec<UpBlock>,            // up[i] maps level i+1 -> level i
    out: Vec<(Conv, BatchNorm)>, // out[i] at level i
}

impl Neck3d {
    /// Registers the neck for `cin` input channels and `cout` output channels under `prefix`.
    pub fn new<T: Float>(
        store: &mut ParamStore<T>,
        rng: &mut SeededRng,
        prefix: &str,
        cin: usize,
        cout: usize,
    ) -> Self {
        let chans = [cin, cin * 2, cin * 4];
        let mut down = Vec::new();
        let mut prev = cin;
        for (i, &c) in chans.iter().enumerate() {
            let s = if i == 0 { 1 } else { 2 };
            let p = format!("{prefix}.down_layer_{i}.0");
            let cm = |store: &mut ParamStore<T>,
                      rng: &mut SeededRng,
                      n: &str,
                      a: usize,
                      b: usize,
                      k: usize,
                      st: usize,
                      pad: usize| {
                (
                    Conv::new(
                        store,
                        rng,
                        &format!("{p}.{n}.conv"),
                        ConvSpec {
                            rank: 3,
                            cin: a,
                            cout: b,
                            k,
                            stride: st,
                            pad,
                            ..ConvSpec::default()
                        },
                    ),
                    BatchNorm::new(store, &format!("{p}.{n}.bn"), b, true, false),
                )
            };
            let conv0 = cm(store, rng, "conv0", prev, c, 3, s, 1);
            let conv1 = cm(store, rng, "conv1", c, c, 3, 1, 1);
            let down_p = (s != 1).then(|| cm(store, rng, "downsample", prev, c, 1, s, 0));
            down.push(ResModule {
                conv0,
                conv1,
                down: down_p,
            });
            prev = c;
        }
        let mut up = Vec::new();
        for i in 0..2 {
            let (a, b) = (chans[i + 1], chans[i]);
            let p = format!("{prefix}.up_block_{}", i + 1);
            up.push(UpBlock {
                convt: ConvT3::new(store, rng, &format!("{p}.0"), a, b, 2, 2),
                bn0: BatchNorm::new(store, &format!("{p}.1"), b, true, false),
                conv: Conv::new(
                    store,
                    rng,
                    &format!("{p}.3"),
                    ConvSpec {
                        rank: 3,
                        cin: b,
                        cout: b,
                        k: 3,
                        pad: 1,
                        init: Init::Default,
                        ..ConvSpec::default()
                    },
                ),
                bn1: BatchNorm::new(store, &format!("{p}.4"), b, true, false),
            });
        }
        let out = (0..3)
            .map(|i| {
                let p = format!("{prefix}.out_block_{i}");
                (
                    Conv::new(
                        store,
                        rng,
                        &format!("{p}.0"),
                        ConvSpec {
                            rank: 3,
                            cin: chans[i],
                            cout,
                            k: 3,
                            pad: 1,
                            init: Init::Default,
                            ..ConvSpec::default()
                        },
                    ),
                    BatchNorm::new(store, &format!("{p}.1"), cout, true, false),
                )
            })
            .collect();
        Self { down, up, out }
    }

    /// [O0, O1, O2] from the volume x (1, C, X, Y, Z).
    pub fn forward<T: Float>(&self, ctx: &Ctx<T>, x: &Tensor<T>) -> Vec<Tensor<T>> {
        let mut d = Vec::new();
        let mut h = x.clone();
        for m in &self.down {
            let y = m.conv0.0.forward_bn(ctx, &h, &m.conv0.1, true);
            let y = m.conv1.0.forward_bn(ctx, &y, &m.conv1.1, false);
            let id = match &m.down {
                Some((c, b)) => c.forward_bn(ctx, &h, b, false),
                None => h.clone(),
            };
            h = y.add_relu(&id);
            d.push(h.clone());
        }
        let outb = |i: usize, t: &Tensor<T>| self.out[i].0.forward_bn(ctx, t, &self.out[i].1, true);
        let o2 = outb(2, &d[2]);
        let mut t = d[2].clone();
        let mut outs = vec![o2];
        for i in (0..2).rev() {
            let u = &self.up[i];
            let y = u.bn0.forward_act(ctx, &u.convt.forward(ctx, &t), true);
            let y = u.conv.forward_bn(ctx, &y, &u.bn1, true);
            t = d[i].add(&y);
            outs.push(outb(i, &t));
        }
        outs.reverse();
        outs
    }
}
