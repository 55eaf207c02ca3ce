//! Batch normalisation (train, train with its ReLU, eval) and the per-channel affine map as graph ops over the
//! raw passes of `kernels::norm`.

use crate::kernels::norm::{
    BatchStats, batch_norm_train_backward, batch_norm_train_forward, channel_affine_forward,
    channel_scale, per_channel_sum,
};
use crate::tensor::{Float, Tensor};

fn dims<T: Float>(x: &Tensor<T>) -> (usize, usize, usize) {
    assert!(
        x.rank() >= 2,
        "batch norm input must be (N, C, ...), got {:?}",
        x.shape()
    );
    let (n, c) = (x.dim(0), x.dim(1));
    (n, c, x.numel() / (n * c).max(1))
}

impl<T: Float> Tensor<T> {
    /// y[n, c, ..] = x[n, c, ..] · scale[c] + shift[c]; gradients to x, scale and shift.
    pub fn channel_affine(&self, scale: &Tensor<T>, shift: &Tensor<T>) -> Tensor<T> {
        let (n, c, s) = dims(self);
        assert!(
            scale.shape() == [c] && shift.shape() == [c],
            "channel_affine: scale/shift must be ({c})"
        );
        let (a, b) = (scale.to_vec(), shift.to_vec());
        let y = channel_affine_forward(self.data(), (n, c, s), &a, &b);
        let xt = self.clone();
        Tensor::from_op(
            y,
            self.shape().to_vec(),
            "channel_affine",
            vec![self.clone(), scale.clone(), shift.clone()],
            move |g, needs| {
                let gd = g.data();
                let xd = xt.data();
                let gx = needs[0]
                    .then(|| Tensor::from_vec(channel_scale(gd, (n, c, s), &a), xt.shape()));
                let dims = (n, c, s);
                let ga = needs[1]
                    .then(|| Tensor::from_vec(per_channel_sum(dims, &|i| gd[i] * xd[i]), &[c]));
                let gb =
                    needs[2].then(|| Tensor::from_vec(per_channel_sum(dims, &|i| gd[i]), &[c]));
                vec![gx, ga, gb]
            },
        )
    }

    /// Eval-mode batch norm with running statistics: y = (x - rm) / sqrt(rv + eps) · γ + β. γ and β may be
    /// frozen (no grad) or trainable; the statistics are constants.
    pub fn batch_norm_eval(
        &self,
        gamma: &Tensor<T>,
        beta: &Tensor<T>,
        running_mean: &[f64],
        running_var: &[f64],
        eps: f64,
    ) -> Tensor<T> {
        let (scale, shift) = Self::bn_eval_affine(gamma, beta, running_mean, running_var, eps);
        self.channel_affine(&scale, &shift)
    }

    /// The per-channel affine map of an eval-mode batch norm, `y = x·scale + shift` with scale = γ / sqrt(rv +
    /// eps) and shift = β - rm·scale, as differentiable functions of γ and β.
    pub fn bn_eval_affine(
        gamma: &Tensor<T>,
        beta: &Tensor<T>,
        running_mean: &[f64],
        running_var: &[f64],
        eps: f64,
    ) -> (Tensor<T>, Tensor<T>) {
        let c = gamma.numel();
        let inv: Vec<f64> = running_var.iter().map(|v| 1.0 / (v + eps).sqrt()).collect();
        let inv_t = Tensor::<T>::from_f64s(&inv, &[c]);
        let rm = Tensor::<T>::from_f64s(running_mean, &[c]);
        let scale = gamma.mul(&inv_t);
        let shift = beta.sub(&rm.mul(&scale));
        (scale, shift)
    }

    /// Training-mode batch norm with batch statistics (biased variance), y = x̂ · γ + β. Returns the output and
    /// the batch statistics for [`BatchStats::update_running`]. Backward through x, γ and β.
    pub fn batch_norm_train(
        &self,
        gamma: &Tensor<T>,
        beta: &Tensor<T>,
        eps: f64,
    ) -> (Tensor<T>, BatchStats) {
        self.batch_norm_train_act(gamma, beta, eps, false)
    }

    /// `relu(batch_norm_train(..))` as one op (docs/architecture.md "Wide elementwise loops"): the ReLU in
    /// BN's output pass, and backward BN's passes with the output gradient kept only where
    /// the output is positive, the ReLU's rule (the mask recomputed from x). The values of the two ops.
    pub fn batch_norm_train_relu(
        &self,
        gamma: &Tensor<T>,
        beta: &Tensor<T>,
        eps: f64,
    ) -> (Tensor<T>, BatchStats) {
        self.batch_norm_train_act(gamma, beta, eps, true)
    }

    fn batch_norm_train_act(
        &self,
        gamma: &Tensor<T>,
        beta: &Tensor<T>,
        eps: f64,
        relu: bool,
    ) -> (Tensor<T>, BatchStats) {
        let dims = dims(self);
        let (n, c, s) = dims;
        assert!(
            gamma.shape() == [c] && beta.shape() == [c],
            "batch_norm: gamma/beta must be ({c})"
        );
        assert!(n * s > 0, "batch_norm over an empty batch");
        let (gm, bt) = (gamma.to_vec(), beta.to_vec());
        let fwd = batch_norm_train_forward(self.data(), dims, &gm, &bt, eps, relu);
        let shape = self.shape().to_vec();
        // x̂ is recomputed from x where the backward reads it, not stored (one pass over memory fewer)
        let (x, mean, inv) = (self.clone(), fwd.mean.clone(), fwd.inv.clone());
        let out = Tensor::from_op(
            fwd.y,
            shape.clone(),
            if relu {
                "batch_norm_relu"
            } else {
                "batch_norm"
            },
            vec![self.clone(), gamma.clone(), beta.clone()],
            move |g, needs| {
                let relu = relu.then_some(&bt[..]);
                let (gx, sums) = batch_norm_train_backward(
                    g.data(),
                    x.data(),
                    &mean,
                    &inv,
                    &gm,
                    relu,
                    dims,
                    needs[0],
                );
                let col = |k: usize| {
                    Tensor::from_f64s(
                        &sums.iter().map(|s| [s.0, s.1][k]).collect::<Vec<_>>(),
                        &[c],
                    )
                };
                vec![
                    gx.map(|gx| Tensor::from_vec(gx, &shape)),
                    needs[1].then(|| col(1)),
                    needs[2].then(|| col(0)),
                ]
            },
        );
        let count = n * s;
        (
            out,
            BatchStats {
                mean: fwd.mean,
                var: fwd.var,
                count,
            },
        )
    }
}
