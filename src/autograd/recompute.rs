//! Recomputation in backward (gradient checkpointing): run a pure function of its inputs without recording a graph, and recompute it with
//! recording when its gradient is needed (`torch.utils.checkpoint`). Memory then holds only the function's
//! inputs and output between forward and backward, at the price of a second forward in backward.

use super::{enable_grad, no_grad};
use crate::tensor::{Float, Tensor};

/// `f(inputs)` computed without keeping its intermediate activations. When gradients are enabled and an input
/// requires grad, the result records one op whose backward re-runs `f` on fresh leaves with recording on,
/// back-propagates the output gradient through that recomputation, and returns the leaves' gradients.
///
/// `f` must compute its result from `inputs` alone (parameters included: pass them as inputs) and be
/// deterministic, so that the recomputation equals the forward bit for bit. Gradients then equal those of
/// running `f` directly up to the order in which contributions are summed.
pub fn recompute<T, F>(inputs: &[Tensor<T>], f: F) -> Tensor<T>
where
    T: Float,
    F: Fn(&[Tensor<T>]) -> Tensor<T> + Send + 'static,
{
    let out = no_grad(|| f(inputs));
    let saved: Vec<Tensor<T>> = inputs.to_vec();
    Tensor::from_op_shared(
        out.data_arc(),
        out.shape().to_vec(),
        "recompute",
        inputs.to_vec(),
        move |g, needs| {
            let leaves: Vec<Tensor<T>> = saved
                .iter()
                .zip(needs)
                .map(|(t, &n)| {
                    if n {
                        t.detach().with_grad()
                    } else {
                        t.detach()
                    }
                })
                .collect();
            drop(saved);
            let y = enable_grad(|| f(&leaves));
            y.backward_with(g.clone());
            drop(y);
            leaves
                .iter()
                .zip(needs)
                .map(|(l, &n)| n.then(|| l.grad().unwrap_or_else(|| Tensor::zeros(l.shape()))))
                .collect()
        },
    )
}
