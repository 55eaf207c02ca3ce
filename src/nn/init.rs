//! Parameter initialisers matching PyTorch / mmcv: kaiming (normal, fan_out, ReLU gain; uniform with a = √5,
//! PyTorch's default for conv and linear), xavier-uniform, normal(0, σ), constants and the focal prior bias.

use crate::tensor::{Float, SeededRng, Tensor};

/// (fan_in, fan_out) of a weight of shape (out, in, k...) (conv) or (out, in) (linear).
pub fn fans(shape: &[usize]) -> (usize, usize) {
    let rf: usize = shape[2..].iter().product::<usize>().max(1);
    (shape.get(1).copied().unwrap_or(1) * rf, shape[0] * rf)
}

/// mmcv `kaiming_init(mode="fan_out", nonlinearity="relu", distribution="normal")`: N(0, 2 / fan_out).
pub fn kaiming_normal_fan_out<T: Float>(shape: &[usize], rng: &mut SeededRng) -> Tensor<T> {
    let (_, fo) = fans(shape);
    Tensor::randn(shape, 0.0, (2.0 / fo as f64).sqrt(), rng)
}

/// PyTorch's default conv / linear init: kaiming_uniform(a = √5) = U(-1/√fan_in, 1/√fan_in).
pub fn kaiming_uniform_default<T: Float>(shape: &[usize], rng: &mut SeededRng) -> Tensor<T> {
    let (fi, _) = fans(shape);
    let b = 1.0 / (fi.max(1) as f64).sqrt();
    Tensor::rand_uniform(shape, -b, b, rng)
}

/// PyTorch's default bias init: U(-1/√fan_in, 1/√fan_in) with the weight's fan_in.
pub fn default_bias<T: Float>(n: usize, fan_in: usize, rng: &mut SeededRng) -> Tensor<T> {
    let b = 1.0 / (fan_in.max(1) as f64).sqrt();
    Tensor::rand_uniform(&[n], -b, b, rng)
}

/// xavier_uniform: U(-a, a), a = √(6 / (fan_in + fan_out)).
pub fn xavier_uniform<T: Float>(shape: &[usize], rng: &mut SeededRng) -> Tensor<T> {
    let (fi, fo) = fans(shape);
    let a = (6.0 / (fi + fo).max(1) as f64).sqrt();
    Tensor::rand_uniform(shape, -a, a, rng)
}

/// N(0, std²).
pub fn normal<T: Float>(shape: &[usize], std: f64, rng: &mut SeededRng) -> Tensor<T> {
    Tensor::randn(shape, 0.0, std, rng)
}

/// The focal-loss prior bias: -ln((1 - p) / p), -4.59512 for p = 0.01.
pub fn prior_bias(p: f64) -> f64 {
    -((1.0 - p) / p).ln()
}
