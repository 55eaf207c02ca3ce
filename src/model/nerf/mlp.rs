//! VanillaNeRF (docs/reference.md, "NeRF MLP"): base MLP over [PE(x), feature] with the input concatenated after
//! the last base
//! layer, a density head (ReLU), a bottleneck, and a colour head over [bottleneck, PE(view)] (sigmoid).
//! Parameter names follow NeRF-Det (`nerf_mlp.mlp.base.hidden_layers.i`, ...); every Linear is xavier-uniform
//! with zero bias.

use crate::config::{DensityActivation, NerfConfig};
use crate::nn::layers::{Init, Linear};
use crate::nn::{Ctx, ParamStore};
use crate::tensor::{Float, SeededRng, Tensor};

/// The shared NeRF MLP.
#[derive(Clone, Debug)]
pub struct VanillaNerf {
    base: Vec<Linear>,
    sigma: Linear,
    bottleneck: Linear,
    rgb_hidden: Linear,
    rgb_out: Linear,
    /// Position-encoding frequencies.
    pub pos_freqs: usize,
    /// View-encoding frequencies.
    pub dir_freqs: usize,
    /// σ of the voxel-opacity queries ([`Self::query_density`]); rendering always uses ReLU.
    pub opacity_activation: DensityActivation,
}

/// σ from the density layer's output `raw` under `act` (docs/decisions.md, "NeRF couplings").
pub fn density<T: Float>(raw: &Tensor<T>, act: DensityActivation) -> Tensor<T> {
    match act {
        DensityActivation::Relu => raw.relu(),
        DensityActivation::Softplus => raw.softplus(),
    }
}

/// Output width of the sinusoidal encoding of a 3-vector with `l` frequencies.
pub fn encoded_dim(l: usize) -> usize {
    3 + 6 * l
}

impl VanillaNerf {
    /// Registers the MLP under `prefix` (`nerf_mlp.mlp`) for `feature_dim`-wide conditioning features.
    pub fn new<T: Float>(
        store: &mut ParamStore<T>,
        rng: &mut SeededRng,
        prefix: &str,
        feature_dim: usize,
        cfg: &NerfConfig,
    ) -> Self {
        let nin = encoded_dim(cfg.pos_freqs) + feature_dim;
        let w = cfg.net_width;
        let lin =
            |store: &mut ParamStore<T>, rng: &mut SeededRng, name: String, a: usize, b: usize| {
                Linear::new(store, rng, &name, a, b, Init::Xavier)
            };
        let base = (0..cfg.net_depth)
            .map(|i| {
                let a = if i == 0 { nin } else { w };
                lin(store, rng, format!("{prefix}.base.hidden_layers.{i}"), a, w)
            })
            .collect();
        let skip = w + nin;
        let sigma = lin(
            store,
            rng,
            format!("{prefix}.sigma_layer.output_layer"),
            skip,
            1,
        );
        if cfg.density_bias_init != 0.0 {
            store
                .set(
                    &format!("{}.bias", sigma.name),
                    Tensor::full(&[1], T::from_f64(cfg.density_bias_init)),
                )
                .expect("the density bias is registered with shape [1]");
        }
        let bottleneck = lin(
            store,
            rng,
            format!("{prefix}.bottleneck_layer.output_layer"),
            skip,
            w,
        );
        let rgb_hidden = lin(
            store,
            rng,
            format!("{prefix}.rgb_layer.hidden_layers.0"),
            w + encoded_dim(cfg.dir_freqs),
            cfg.net_width_condition,
        );
        let rgb_out = lin(
            store,
            rng,
            format!("{prefix}.rgb_layer.output_layer"),
            cfg.net_width_condition,
            3,
        );
        Self {
            base,
            sigma,
            bottleneck,
            rgb_hidden,
            rgb_out,
            pos_freqs: cfg.pos_freqs,
            dir_freqs: cfg.dir_freqs,
            opacity_activation: cfg.opacity_activation,
        }
    }

    /// The sinusoidal encoding PE(x) of points `x` (N, 3) that the base MLP reads: (N, 3 + 6·pos_freqs).
    pub fn encode_positions<T: Float>(&self, x: &Tensor<T>) -> Tensor<T> {
        x.sinusoidal_encoding(self.pos_freqs)
    }

    /// The base MLP's output concatenated with its input: (N, W + in).
    fn base_out<T: Float>(&self, ctx: &Ctx<T>, x: &Tensor<T>, feat: &Tensor<T>) -> Tensor<T> {
        self.base_out_encoded(ctx, &self.encode_positions(x), feat)
    }

    /// [`Self::base_out`] from already encoded positions `pe` (N, 3 + 6·pos_freqs).
    fn base_out_encoded<T: Float>(
        &self,
        ctx: &Ctx<T>,
        pe: &Tensor<T>,
        feat: &Tensor<T>,
    ) -> Tensor<T> {
        let inp = Tensor::concat(&[pe.clone(), feat.clone()], 1);
        let mut h = inp.clone();
        for l in &self.base {
            h = l.forward(ctx, &h).relu();
        }
        Tensor::concat(&[h, inp], 1)
    }

    /// The voxel-opacity density σ = act(sigma(base)) at points `x` (N, 3) with features `feat` (N, F): (N, 1),
    /// act = [`Self::opacity_activation`].
    pub fn query_density<T: Float>(
        &self,
        ctx: &Ctx<T>,
        x: &Tensor<T>,
        feat: &Tensor<T>,
    ) -> Tensor<T> {
        self.query_density_encoded(ctx, &self.encode_positions(x), feat)
    }

    /// [`Self::query_density`] from encoded positions `pe` ([`Self::encode_positions`]): OOM queries several
    /// views per voxel and encodes each voxel once.
    pub fn query_density_encoded<T: Float>(
        &self,
        ctx: &Ctx<T>,
        pe: &Tensor<T>,
        feat: &Tensor<T>,
    ) -> Tensor<T> {
        density(
            &self
                .sigma
                .forward(ctx, &self.base_out_encoded(ctx, pe, feat)),
            self.opacity_activation,
        )
    }

    /// (rgb (N, 3) in (0, 1), σ (N, 1)) at points `x` seen along directions `dirs` (N, 3).
    pub fn forward<T: Float>(
        &self,
        ctx: &Ctx<T>,
        x: &Tensor<T>,
        dirs: &Tensor<T>,
        feat: &Tensor<T>,
    ) -> (Tensor<T>, Tensor<T>) {
        let b = self.base_out(ctx, x, feat);
        let sigma = self.sigma.forward(ctx, &b).relu();
        let bott = self.bottleneck.forward(ctx, &b);
        let h = Tensor::concat(&[bott, dirs.sinusoidal_encoding(self.dir_freqs)], 1);
        let rgb = self
            .rgb_out
            .forward(ctx, &self.rgb_hidden.forward(ctx, &h).relu())
            .sigmoid();
        (rgb, sigma)
    }
}
