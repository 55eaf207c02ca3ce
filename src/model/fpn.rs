//! FPN with mmdet structure and names (`lateral_convs.i.conv`, `fpn_convs.i.conv`; docs/reference.md, "FPN"): 1x1
//! laterals, nearest upsampling to the exact size of the next finer map, 3x3 output convs, xavier init. Only P2
//! (stride 4) feeds the volume, so only `fpn_convs.0` is evaluated; the other output convs exist for weight
//! compatibility and receive no gradient (as in the reference).

use crate::nn::layers::{Conv, ConvSpec, Init};
use crate::nn::{Ctx, ParamStore};
use crate::tensor::{Float, SeededRng, Tensor};

/// The FPN.
#[derive(Clone, Debug)]
pub struct Fpn {
    laterals: Vec<Conv>,
    outs: Vec<Conv>,
}

impl Fpn {
    /// Registers an FPN from `in_channels` (C2..C5) to `out` channels under `prefix`.
    pub fn new<T: Float>(
        store: &mut ParamStore<T>,
        rng: &mut SeededRng,
        prefix: &str,
        in_channels: [usize; 4],
        out: usize,
    ) -> Self {
        let laterals = (0..4)
            .map(|i| {
                Conv::new(
                    store,
                    rng,
                    &format!("{prefix}.lateral_convs.{i}.conv"),
                    ConvSpec {
                        cin: in_channels[i],
                        cout: out,
                        k: 1,
                        bias: true,
                        init: Init::Xavier,
                        ..ConvSpec::default()
                    },
                )
            })
            .collect();
        let outs = (0..4)
            .map(|i| {
                Conv::new(
                    store,
                    rng,
                    &format!("{prefix}.fpn_convs.{i}.conv"),
                    ConvSpec {
                        cin: out,
                        cout: out,
                        k: 3,
                        pad: 1,
                        bias: true,
                        init: Init::Xavier,
                        trainable: i == 0,
                        ..ConvSpec::default()
                    },
                )
            })
            .collect();
        Self { laterals, outs }
    }

    /// P2 from C2..C5.
    pub fn forward_p2<T: Float>(&self, ctx: &Ctx<T>, feats: &[Tensor<T>]) -> Tensor<T> {
        let mut lat: Vec<Tensor<T>> = self
            .laterals
            .iter()
            .zip(feats)
            .map(|(l, f)| l.forward(ctx, f))
            .collect();
        for i in (1..4).rev() {
            let (h, w) = (lat[i - 1].dim(2), lat[i - 1].dim(3));
            let up = lat[i].upsample_nearest2d(h, w);
            lat[i - 1] = lat[i - 1].add(&up);
        }
        self.outs[0].forward(ctx, &lat[0])
    }
}
