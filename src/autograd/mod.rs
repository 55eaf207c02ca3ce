//! Reverse-mode automatic differentiation over a dynamic graph.
//!
//! Every op that has an input requiring grad records a [`GradFn`]: edges to its inputs' graph nodes and a
//! backward closure that maps the output gradient to input gradients. An edge holds an input's node, id and
//! shape but not its data, so a forward value stays in memory only while a closure that needs it (or the
//! caller) holds it. [`Tensor::backward`] walks the graph in reverse topological order,
//! accumulates gradients where a value is used more than once, stores them on leaves, and releases each node's
//! closure (and the buffers it saved) as soon as it has run. Tensors built from inputs that need no gradient
//! (frozen parameters, data) carry no node and cost no backward work.

pub mod gradcheck;
pub mod mode;
pub mod profile;
pub mod recompute;

pub use mode::{NoGradGuard, enable_grad, is_grad_enabled, no_grad};
pub use recompute::recompute;

use std::collections::{HashMap, HashSet};

pub use crate::tensor::{BackwardFn, GradFn};
use crate::tensor::{Edge, Float, Tensor};

/// What [`profile`] charges the sums of gradients that reach one value along several paths to.
const SUMS: &str = "(gradient sums)";

/// Adds two gradients of the same shape (no graph): `a + b`, into `a`'s buffer when `a` is its only owner (a
/// gradient usually is), so no new buffer and no zero-fill; the same sums in the same order either way.
pub(crate) fn add_grads<T: Float>(a: Tensor<T>, b: &Tensor<T>) -> Tensor<T> {
    use rayon::prelude::*;
    assert_eq!(
        a.shape(),
        b.shape(),
        "gradient shape mismatch in accumulation"
    );
    let shape = a.shape().to_vec();
    let mut data = a.into_vec();
    data.par_chunks_mut(crate::ops::CHUNK)
        .zip(b.data().par_chunks(crate::ops::CHUNK))
        .for_each(|(d, s)| d.iter_mut().zip(s).for_each(|(x, &y)| *x += y));
    Tensor::from_vec(data, &shape)
}

impl<T: Float> Tensor<T> {
    /// Back-propagates from this scalar: every leaf that requires grad and contributed to it receives
    /// d(self)/d(leaf), added to any gradient it already holds. The graph is released as it is walked, so
    /// calling backward twice through the same ops panics.
    pub fn backward(&self) {
        assert_eq!(
            self.numel(),
            1,
            "backward() needs a scalar, got shape {:?}",
            self.shape()
        );
        self.backward_with(Tensor::ones(self.shape()));
    }

    /// Back-propagates a given output gradient (same shape as `self`).
    pub fn backward_with(&self, seed: Tensor<T>) {
        assert_eq!(seed.shape(), self.shape(), "backward seed shape mismatch");
        if !self.requires_grad() {
            return;
        }
        let _guard = NoGradGuard::new();
        let mut order = topo_order(Edge::of(self));
        let mut grads: HashMap<u64, Tensor<T>> = HashMap::new();
        grads.insert(self.id(), seed);
        // pop from the back: each node is dropped as soon as it has been processed
        while let Some(e) = order.pop() {
            let Some(g) = grads.remove(&e.id) else {
                continue;
            };
            let node = e.node.as_ref().expect("graph edge without node");
            if node.is_leaf {
                profile::backward(SUMS, || {
                    let mut slot = node.grad.lock().unwrap();
                    *slot = Some(match slot.take() {
                        Some(old) => add_grads(old, &g),
                        None => g,
                    });
                });
                continue;
            }
            let f = node.grad_fn.lock().unwrap().take().unwrap_or_else(|| {
                panic!("backward through a released graph (was backward() already called on it?)")
            });
            let needs: Vec<bool> = f.inputs.iter().map(|i| i.node.is_some()).collect();
            let inputs = f.inputs;
            let name = f.name;
            let in_grads = profile::backward(name, || (f.backward)(&g, &needs));
            drop(g);
            assert_eq!(
                in_grads.len(),
                inputs.len(),
                "op {name} returned the wrong number of gradients"
            );
            profile::backward(SUMS, || {
                for ((inp, ig), need) in inputs.iter().zip(in_grads).zip(&needs) {
                    let (Some(ig), true) = (ig, *need) else {
                        continue;
                    };
                    assert_eq!(
                        ig.shape(),
                        &inp.shape[..],
                        "op {name} returned a gradient of the wrong shape"
                    );
                    let e = grads.remove(&inp.id);
                    grads.insert(
                        inp.id,
                        match e {
                            Some(old) => add_grads(old, &ig),
                            None => ig,
                        },
                    );
                }
            });
        }
    }
}

/// Graph nodes reachable from `root` through recorded ops, in topological order (inputs before outputs).
fn topo_order<T: Float>(root: Edge<T>) -> Vec<Edge<T>> {
    let mut order = Vec::new();
    let mut visited = HashSet::new();
    // iterative DFS: (edge, children_pushed)
    let mut stack: Vec<(Edge<T>, bool)> = vec![(root, false)];
    while let Some((e, expanded)) = stack.pop() {
        if expanded {
            order.push(e);
            continue;
        }
        if !visited.insert(e.id) {
            continue;
        }
        let inputs: Vec<Edge<T>> = match &e.node {
            Some(n) => n
                .grad_fn
                .lock()
                .unwrap()
                .as_ref()
                .map(|f| f.inputs.clone())
                .unwrap_or_default(),
            None => vec![],
        };
        stack.push((e, true));
        for i in inputs {
            if i.node.is_some() && !visited.contains(&i.id) {
                stack.push((i, false));
            }
        }
    }
    order
}
