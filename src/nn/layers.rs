//! Layers as (name prefix, hyper-parameters): they register their tensors in a [`ParamStore`] and read them
//! back in `forward`.

use super::{Ctx, ParamStore, init};
use crate::ops::conv::ConvEpilogue;
use crate::tensor::{Float, SeededRng, Tensor};

/// How a conv's weight is initialised.
#[derive(Clone, Copy, Debug)]
pub enum Init {
    /// mmcv ConvModule: kaiming normal, fan_out, ReLU gain; bias 0.
    KaimingFanOut,
    /// PyTorch default: kaiming_uniform(a = √5); bias U(±1/√fan_in).
    Default,
    /// xavier_uniform; bias 0.
    Xavier,
    /// N(0, std²); bias given.
    Normal(f64, f64),
    /// All zeros (weight and bias).
    Zeros,
}

fn init_weight<T: Float>(init: Init, shape: &[usize], rng: &mut SeededRng) -> Tensor<T> {
    match init {
        Init::KaimingFanOut => init::kaiming_normal_fan_out(shape, rng),
        Init::Default => init::kaiming_uniform_default(shape, rng),
        Init::Xavier => init::xavier_uniform(shape, rng),
        Init::Normal(s, _) => init::normal(shape, s, rng),
        Init::Zeros => Tensor::zeros(shape),
    }
}

fn init_bias<T: Float>(init: Init, n: usize, fan_in: usize, rng: &mut SeededRng) -> Tensor<T> {
    match init {
        Init::Default => init::default_bias(n, fan_in, rng),
        Init::Normal(_, b) => Tensor::full(&[n], T::from_f64(b)),
        _ => Tensor::zeros(&[n]),
    }
}

/// A 2D or 3D convolution `name.weight` (+ `name.bias`).
#[derive(Clone, Debug)]
pub struct Conv {
    /// Name prefix.
    pub name: String,
    /// Spatial rank (2 or 3).
    pub rank: usize,
    /// Stride (per axis, same for all).
    pub stride: usize,
    /// Padding.
    pub pad: usize,
    /// Has a bias.
    pub bias: bool,
}

/// What a [`Conv`] is: its rank (2 or 3), channels, cubic kernel size, stride and padding (the same on every axis),
/// whether it has a bias, how it is initialised, and whether it trains. `Default` is a 2D 1x1 conv, stride 1,
/// no padding, no bias, mmcv's kaiming fan-out init, trainable; call sites name only what differs:
/// `ConvSpec { cin: 64, cout: 64, k: 3, pad: 1, ..ConvSpec::default() }`.
#[derive(Clone, Copy, Debug)]
pub struct ConvSpec {
    /// Spatial rank: 2 (images) or 3 (volumes).
    pub rank: usize,
    /// Input channels.
    pub cin: usize,
    /// Output channels.
    pub cout: usize,
    /// Kernel size along every axis.
    pub k: usize,
    /// Stride along every axis.
    pub stride: usize,
    /// Zero padding along every axis.
    pub pad: usize,
    /// A `name.bias` parameter.
    pub bias: bool,
    /// Weight (and bias) initialisation.
    pub init: Init,
    /// False for a frozen conv (no gradient, no update).
    pub trainable: bool,
}

impl Default for ConvSpec {
    fn default() -> Self {
        Self {
            rank: 2,
            cin: 1,
            cout: 1,
            k: 1,
            stride: 1,
            pad: 0,
            bias: false,
            init: Init::KaimingFanOut,
            trainable: true,
        }
    }
}

impl Conv {
    /// Registers the conv `spec` under `name` (`name.weight` (cout, cin, k, ..), and `name.bias` if it has one).
    pub fn new<T: Float>(
        store: &mut ParamStore<T>,
        rng: &mut SeededRng,
        name: &str,
        spec: ConvSpec,
    ) -> Self {
        let ConvSpec {
            rank,
            cin,
            cout,
            k,
            stride,
            pad,
            bias,
            init,
            trainable,
        } = spec;
        let mut shape = vec![cout, cin];
        shape.extend(std::iter::repeat_n(k, rank));
        store.param(
            &format!("{name}.weight"),
            init_weight(init, &shape, rng),
            trainable,
        );
        if bias {
            let fi = cin * k.pow(rank as u32);
            store.param(
                &format!("{name}.bias"),
                init_bias(init, cout, fi, rng),
                trainable,
            );
        }
        Self {
            name: name.to_string(),
            rank,
            stride,
            pad,
            bias,
        }
    }
    /// Applies the conv.
    pub fn forward<T: Float>(&self, ctx: &Ctx<T>, x: &Tensor<T>) -> Tensor<T> {
        let b = self.bias.then(|| ctx.p(&format!("{}.bias", self.name)));
        self.apply(ctx, x, ConvEpilogue::bias(b.as_ref()))
    }

    fn apply<T: Float>(&self, ctx: &Ctx<T>, x: &Tensor<T>, epi: ConvEpilogue<T>) -> Tensor<T> {
        let w = ctx.p(&format!("{}.weight", self.name));
        if self.rank == 2 {
            x.conv2d_with(&w, epi, [self.stride; 2], [self.pad; 2])
        } else {
            x.conv3d_with(&w, epi, [self.stride; 3], [self.pad; 3])
        }
    }

    /// `relu?(bn(conv(x)))`. A BN that applies its running statistics (eval mode, or a frozen backbone's) is
    /// folded into the conv: its per-channel scale on the weights and its shift as the bias, applied with the
    /// ReLU in the conv's GEMM ([`ConvEpilogue`]), so neither is a pass of its own. A training-mode BN and its
    /// ReLU run as ops after the conv. docs/architecture.md, "Eval-mode BN and ReLU in the conv's store".
    pub fn forward_bn<T: Float>(
        &self,
        ctx: &Ctx<T>,
        x: &Tensor<T>,
        bn: &BatchNorm,
        relu: bool,
    ) -> Tensor<T> {
        let Some((scale, shift)) = bn.eval_affine(ctx) else {
            return bn.forward_act(ctx, &self.forward(ctx, x), relu);
        };
        // BN(conv + b) = conv·s + (b·s + t)
        let bias = match self.bias {
            true => ctx
                .p(&format!("{}.bias", self.name))
                .mul(&scale)
                .add(&shift),
            false => shift,
        };
        let epi = ConvEpilogue {
            scale: Some(&scale),
            bias: Some(&bias),
            relu,
        };
        self.apply(ctx, x, epi)
    }
}

/// A transposed 3D convolution `name.weight` (Cin, Cout, k, k, k), no bias.
#[derive(Clone, Debug)]
pub struct ConvT3 {
    /// Name prefix.
    pub name: String,
    /// Stride.
    pub stride: usize,
}

impl ConvT3 {
    /// Registers a transposed conv with PyTorch's default init (fan_in computed from dim 1, as PyTorch does).
    pub fn new<T: Float>(
        store: &mut ParamStore<T>,
        rng: &mut SeededRng,
        name: &str,
        cin: usize,
        cout: usize,
        k: usize,
        stride: usize,
    ) -> Self {
        // PyTorch computes fan_in of a ConvTranspose weight (cin, cout, k...) from dim 1: cout·k³
        let b = 1.0 / ((cout * k * k * k) as f64).sqrt();
        store.param(
            &format!("{name}.weight"),
            Tensor::rand_uniform(&[cin, cout, k, k, k], -b, b, rng),
            true,
        );
        Self {
            name: name.to_string(),
            stride,
        }
    }
    /// Applies it.
    pub fn forward<T: Float>(&self, ctx: &Ctx<T>, x: &Tensor<T>) -> Tensor<T> {
        x.conv_transpose3d(
            &ctx.p(&format!("{}.weight", self.name)),
            None,
            [self.stride; 3],
            [0; 3],
            [0; 3],
        )
    }
}

/// Batch norm `name.{weight,bias,running_mean,running_var,num_batches_tracked}`.
#[derive(Clone, Debug)]
pub struct BatchNorm {
    /// Name prefix.
    pub name: String,
    /// Always eval mode (running statistics), as the frozen backbone's BN.
    pub eval_only: bool,
}

/// BN epsilon (PyTorch default).
pub const BN_EPS: f64 = 1e-5;
/// BN momentum (PyTorch default).
pub const BN_MOMENTUM: f64 = 0.1;

impl BatchNorm {
    /// Registers a BN over `c` channels (weight 1, bias 0, running stats 0 / 1).
    pub fn new<T: Float>(
        store: &mut ParamStore<T>,
        name: &str,
        c: usize,
        affine_trainable: bool,
        eval_only: bool,
    ) -> Self {
        store.param(
            &format!("{name}.weight"),
            Tensor::ones(&[c]),
            affine_trainable,
        );
        store.param(
            &format!("{name}.bias"),
            Tensor::zeros(&[c]),
            affine_trainable,
        );
        store.buffer(&format!("{name}.running_mean"), Tensor::zeros(&[c]));
        store.buffer(&format!("{name}.running_var"), Tensor::ones(&[c]));
        store.buffer(&format!("{name}.num_batches_tracked"), Tensor::zeros(&[]));
        Self {
            name: name.to_string(),
            eval_only,
        }
    }
    /// Applies it: batch statistics (and a running-stat update) in training unless `eval_only`.
    pub fn forward<T: Float>(&self, ctx: &Ctx<T>, x: &Tensor<T>) -> Tensor<T> {
        self.forward_act(ctx, x, false)
    }

    /// [`BatchNorm::forward`], then a ReLU if `relu`: in training one op (`Tensor::batch_norm_train_relu`),
    /// with running statistics the affine map and then `relu`.
    pub fn forward_act<T: Float>(&self, ctx: &Ctx<T>, x: &Tensor<T>, relu: bool) -> Tensor<T> {
        if let Some((scale, shift)) = self.eval_affine(ctx) {
            let y = x.channel_affine(&scale, &shift);
            return if relu { y.relu() } else { y };
        }
        let n = |s: &str| format!("{}.{s}", self.name);
        let (g, b) = (ctx.p(&n("weight")), ctx.p(&n("bias")));
        let (y, st) = if relu {
            x.batch_norm_train_relu(&g, &b, BN_EPS)
        } else {
            x.batch_norm_train(&g, &b, BN_EPS)
        };
        ctx.bn_stats.borrow_mut().push((self.name.clone(), st));
        y
    }

    /// Whether it applies its running statistics: in eval mode, or always when `eval_only`.
    pub fn uses_running_stats<T: Float>(&self, ctx: &Ctx<T>) -> bool {
        !ctx.training || self.eval_only
    }

    /// Its map as `y = x·scale + shift` per channel when it applies its running statistics (see
    /// [`Tensor::bn_eval_affine`]); None in training mode.
    pub fn eval_affine<T: Float>(&self, ctx: &Ctx<T>) -> Option<(Tensor<T>, Tensor<T>)> {
        if !self.uses_running_stats(ctx) {
            return None;
        }
        let (g, b) = (
            ctx.p(&format!("{}.weight", self.name)),
            ctx.p(&format!("{}.bias", self.name)),
        );
        let (rm, rv) = self.running(ctx);
        Some(Tensor::bn_eval_affine(&g, &b, &rm, &rv, BN_EPS))
    }

    fn running<T: Float>(&self, ctx: &Ctx<T>) -> (Vec<f64>, Vec<f64>) {
        running_of(ctx.store, &self.name)
    }
}

fn running_of<T: Float>(store: &ParamStore<T>, name: &str) -> (Vec<f64>, Vec<f64>) {
    (
        store.get(&format!("{name}.running_mean")).to_f64_vec(),
        store.get(&format!("{name}.running_var")).to_f64_vec(),
    )
}

/// Writes the running-statistics updates of one training pass into `store` (PyTorch's update with momentum
/// [`BN_MOMENTUM`], `num_batches_tracked` + 1). Every new value is computed from the store as it was before
/// this pass, then all are written, so a layer applied twice in one pass keeps its last update. A batch of
/// scenes applies its passes one after another in scene order (docs/decisions.md, "Batches").
pub fn apply_running_stats<T: Float>(
    store: &mut ParamStore<T>,
    stats: &[(String, crate::kernels::norm::BatchStats)],
) -> crate::error::Result<()> {
    let mut updates = Vec::with_capacity(3 * stats.len());
    for (name, st) in stats {
        let (mut m2, mut v2) = running_of(store, name);
        st.update_running(&mut m2, &mut v2, BN_MOMENTUM);
        let c = m2.len();
        let nb = store
            .get(&format!("{name}.num_batches_tracked"))
            .item()
            .as_f64()
            + 1.0;
        updates.push((format!("{name}.running_mean"), Tensor::from_f64s(&m2, &[c])));
        updates.push((format!("{name}.running_var"), Tensor::from_f64s(&v2, &[c])));
        updates.push((
            format!("{name}.num_batches_tracked"),
            Tensor::from_f64s(&[nb], &[]),
        ));
    }
    for (n, v) in updates {
        store.set(&n, v)?;
    }
    Ok(())
}

/// A trainable linear layer `name.weight` (out, in) + `name.bias` (every linear layer of the model has both).
#[derive(Clone, Debug)]
pub struct Linear {
    /// Name prefix.
    pub name: String,
}

impl Linear {
    /// Registers a linear layer `nin -> nout` initialised by `init`.
    pub fn new<T: Float>(
        store: &mut ParamStore<T>,
        rng: &mut SeededRng,
        name: &str,
        nin: usize,
        nout: usize,
        init: Init,
    ) -> Self {
        store.param(
            &format!("{name}.weight"),
            init_weight(init, &[nout, nin], rng),
            true,
        );
        store.param(
            &format!("{name}.bias"),
            init_bias(init, nout, nin, rng),
            true,
        );
        Self {
            name: name.to_string(),
        }
    }
    /// Applies it over the last axis.
    pub fn forward<T: Float>(&self, ctx: &Ctx<T>, x: &Tensor<T>) -> Tensor<T> {
        let b = ctx.p(&format!("{}.bias", self.name));
        x.linear(&ctx.p(&format!("{}.weight", self.name)), Some(&b))
    }
}
