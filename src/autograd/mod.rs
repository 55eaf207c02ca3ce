//! Reverse-mode automatic differentiation over a dynamic graph.
//!
//! Every op that has an input requiring grad records a [`GradFn`]: edges to its inputs' graph nodes and a
//! backward closure that maps the output gradient to input gradients. An edge holds an input's node, id and
//! shape but not its data, so a forward value stays in memory only while a closure that needs it (or the
//! caller) holds it. [`Tensor::backward`] walks the graph in reverse topological order,
//! accumulates gradients where a value is used more than once, stores them on leaves, and releases each node's
//! closure (and the buffers it saved) as soon as it has run. Tensors built from inputs that need no gradient
//! (frozen parameters, data) carry no node and cost no backward work.

pub mod checkpoint;
pub mod gradcheck;
pub mod profile;

pub use checkpoint::checkpoint;

use std::cell::Cell;
use std::collections::{HashMap, HashSet};
use std::sync::{Arc, Mutex};

use crate::tensor::{Float, Tensor};

/// What [`profile`] charges the sums of gradients that reach one value along several paths to.
const SUMS: &str = "(gradient sums)";

/// The backward closure of one op: `(grad_output, needs_grad_per_input) -> grad per input`.
pub type BackwardFn<T> = Box<dyn FnOnce(&Tensor<T>, &[bool]) -> Vec<Option<Tensor<T>>> + Send>;

/// One input of a recorded op as the graph sees it: identity, shape and node (none when it needs no grad).
pub(crate) struct Edge<T: Float> {
    id: u64,
    shape: Vec<usize>,
    node: Option<Arc<Node<T>>>,
}

impl<T: Float> Edge<T> {
    fn of(t: &Tensor<T>) -> Self {
        Self {
            id: t.inner.id,
            shape: t.inner.shape.clone(),
            node: t.inner.node.clone(),
        }
    }
}

impl<T: Float> Clone for Edge<T> {
    fn clone(&self) -> Self {
        Self {
            id: self.id,
            shape: self.shape.clone(),
            node: self.node.clone(),
        }
    }
}

/// The recorded history of one op result.
pub struct GradFn<T: Float> {
    /// The op's name (for error messages and traces).
    pub name: &'static str,
    inputs: Vec<Edge<T>>,
    backward: BackwardFn<T>,
}

impl<T: Float> GradFn<T> {
    pub(crate) fn new(
        name: &'static str,
        inputs: &[Tensor<T>],
        backward: impl FnOnce(&Tensor<T>, &[bool]) -> Vec<Option<Tensor<T>>> + Send + 'static,
    ) -> Self {
        Self {
            name,
            inputs: inputs.iter().map(Edge::of).collect(),
            backward: Box::new(backward),
        }
    }
}

/// The graph part of a tensor: an op's history (released after backward) or a leaf's gradient slot.
pub(crate) struct Node<T: Float> {
    pub(crate) grad_fn: Mutex<Option<GradFn<T>>>,
    pub(crate) grad: Mutex<Option<Tensor<T>>>,
    pub(crate) is_leaf: bool,
}

impl<T: Float> Node<T> {
    pub(crate) fn leaf() -> Self {
        Self {
            grad_fn: Mutex::new(None),
            grad: Mutex::new(None),
            is_leaf: true,
        }
    }
    pub(crate) fn op(f: GradFn<T>) -> Self {
        Self {
            grad_fn: Mutex::new(Some(f)),
            grad: Mutex::new(None),
            is_leaf: false,
        }
    }
}

thread_local! {
    static NO_GRAD_DEPTH: Cell<usize> = const { Cell::new(0) };
}

/// True unless the current thread is inside a [`no_grad`] scope.
pub fn is_grad_enabled() -> bool {
    NO_GRAD_DEPTH.with(|d| d.get() == 0)
}

/// Guard that disables gradient recording on this thread until dropped.
pub struct NoGradGuard(());

impl NoGradGuard {
    /// Enters a no-grad scope.
    pub fn new() -> Self {
        NO_GRAD_DEPTH.with(|d| d.set(d.get() + 1));
        Self(())
    }
}

impl Default for NoGradGuard {
    fn default() -> Self {
        Self::new()
    }
}

impl Drop for NoGradGuard {
    fn drop(&mut self) {
        NO_GRAD_DEPTH.with(|d| d.set(d.get() - 1));
    }
}

/// Runs `f` with gradient recording disabled on this thread (like `torch.no_grad()`).
pub fn no_grad<R>(f: impl FnOnce() -> R) -> R {
    let _g = NoGradGuard::new();
    f()
}

/// Runs `f` with gradient recording enabled on this thread even inside a [`no_grad`] scope (backward of a
/// [`checkpoint`] recomputes its function this way, like `torch.enable_grad()`).
pub fn enable_grad<R>(f: impl FnOnce() -> R) -> R {
    struct Restore(usize);
    impl Drop for Restore {
        fn drop(&mut self) {
            NO_GRAD_DEPTH.with(|d| d.set(self.0));
        }
    }
    let _restore = Restore(NO_GRAD_DEPTH.with(|d| d.replace(0)));
    f()
}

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
