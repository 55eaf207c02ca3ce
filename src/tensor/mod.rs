//! `Tensor<T>`: contiguous row-major storage, a shape, and (when it takes part in autodiff) a graph node.
//!
//! A tensor is a cheap handle (`Arc`); cloning shares the data. Values are immutable once built: every op
//! returns a new tensor. Gradient tracking is described in [`crate::autograd`].

pub mod element;
pub mod rng;
pub mod shape;

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use crate::autograd::{mode, profile};
pub use element::Float;
pub use rng::{RngState, SeededRng};
pub use shape::numel;

static NEXT_ID: AtomicU64 = AtomicU64::new(1);

// The graph record a tensor carries (its walk in backward is in `crate::autograd`).

/// The backward closure of one op: `(grad_output, needs_grad_per_input) -> grad per input`.
pub type BackwardFn<T> = Box<dyn FnOnce(&Tensor<T>, &[bool]) -> Vec<Option<Tensor<T>>> + Send>;

/// One input of a recorded op as the graph sees it: identity, shape and node (none when it needs no grad).
pub(crate) struct Edge<T: Float> {
    pub(crate) id: u64,
    pub(crate) shape: Vec<usize>,
    pub(crate) node: Option<Arc<Node<T>>>,
}

impl<T: Float> Edge<T> {
    pub(crate) fn of(t: &Tensor<T>) -> Self {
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
    pub(crate) inputs: Vec<Edge<T>>,
    pub(crate) backward: BackwardFn<T>,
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

/// A dense, contiguous, row-major tensor of `f32` or `f64` with optional reverse-mode gradient tracking.
pub struct Tensor<T: Float> {
    pub(crate) inner: Arc<Inner<T>>,
}

pub(crate) struct Inner<T: Float> {
    pub(crate) id: u64,
    pub(crate) data: Arc<Vec<T>>,
    pub(crate) shape: Vec<usize>,
    pub(crate) node: Option<Arc<Node<T>>>,
}

impl<T: Float> Clone for Tensor<T> {
    fn clone(&self) -> Self {
        Self {
            inner: self.inner.clone(),
        }
    }
}

impl<T: Float> std::fmt::Debug for Tensor<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let d = self.data();
        let show = &d[..d.len().min(8)];
        write!(
            f,
            "Tensor<{}>{:?} {:?}{}",
            T::NAME,
            self.shape(),
            show,
            if d.len() > 8 { " ..." } else { "" }
        )?;
        if self.requires_grad() {
            write!(f, " (requires grad)")?;
        }
        Ok(())
    }
}

impl<T: Float> Tensor<T> {
    fn build(data: Arc<Vec<T>>, shape: Vec<usize>, node: Option<Node<T>>) -> Self {
        let node = node.map(Arc::new);
        assert_eq!(
            data.len(),
            numel(&shape),
            "data length {} does not match shape {:?}",
            data.len(),
            shape
        );
        let id = NEXT_ID.fetch_add(1, Ordering::Relaxed);
        Self {
            inner: Arc::new(Inner {
                id,
                data,
                shape,
                node,
            }),
        }
    }

    /// A tensor that owns `data` with the given shape; panics if the length does not match.
    pub fn from_vec(data: Vec<T>, shape: &[usize]) -> Self {
        Self::build(Arc::new(data), shape.to_vec(), None)
    }

    /// A tensor from f64 values, converted to `T`.
    pub fn from_f64s(data: &[f64], shape: &[usize]) -> Self {
        Self::from_vec(data.iter().map(|&v| T::from_f64(v)).collect(), shape)
    }

    /// A 0-dimensional tensor holding one value.
    pub fn scalar(v: T) -> Self {
        Self::from_vec(vec![v], &[])
    }

    /// A tensor filled with `v`.
    pub fn full(shape: &[usize], v: T) -> Self {
        Self::from_vec(vec![v; numel(shape)], shape)
    }

    /// A tensor of zeros.
    pub fn zeros(shape: &[usize]) -> Self {
        Self::full(shape, T::zero())
    }

    /// A tensor of ones.
    pub fn ones(shape: &[usize]) -> Self {
        Self::full(shape, T::one())
    }

    /// 1-D tensor `start, start + step, ...` below `end` (like `torch.arange`).
    pub fn arange(start: f64, end: f64, step: f64) -> Self {
        assert!(step != 0.0, "arange step must be non-zero");
        let n = ((end - start) / step).ceil().max(0.0) as usize;
        Self::from_vec(
            (0..n)
                .map(|i| T::from_f64(start + step * i as f64))
                .collect(),
            &[n],
        )
    }

    /// Uniform values in [lo, hi) drawn from a seeded ChaCha stream.
    pub fn rand_uniform(shape: &[usize], lo: f64, hi: f64, rng: &mut SeededRng) -> Self {
        Self::from_vec(
            (0..numel(shape))
                .map(|_| T::from_f64(rng.uniform_range(lo, hi)))
                .collect(),
            shape,
        )
    }

    /// Normal values N(mean, std²) drawn from a seeded ChaCha stream.
    pub fn randn(shape: &[usize], mean: f64, std: f64, rng: &mut SeededRng) -> Self {
        Self::from_vec(
            (0..numel(shape))
                .map(|_| T::from_f64(mean + std * rng.normal()))
                .collect(),
            shape,
        )
    }

    /// Wraps the result of an op. A graph node is attached only if gradients are enabled and some input
    /// requires grad; otherwise the backward closure (and what it saved) is dropped at once.
    pub(crate) fn from_op(
        data: Vec<T>,
        shape: Vec<usize>,
        name: &'static str,
        inputs: Vec<Tensor<T>>,
        backward: impl FnOnce(&Tensor<T>, &[bool]) -> Vec<Option<Tensor<T>>> + Send + 'static,
    ) -> Self {
        profile::forward(name);
        let track = mode::is_grad_enabled() && inputs.iter().any(|t| t.requires_grad());
        let node = if track {
            Some(Node::op(GradFn::new(name, &inputs, backward)))
        } else {
            None
        };
        Self::build(Arc::new(data), shape, node)
    }

    /// Like [`Tensor::from_op`] but shares an existing buffer (views such as reshape).
    pub(crate) fn from_op_shared(
        data: Arc<Vec<T>>,
        shape: Vec<usize>,
        name: &'static str,
        inputs: Vec<Tensor<T>>,
        backward: impl FnOnce(&Tensor<T>, &[bool]) -> Vec<Option<Tensor<T>>> + Send + 'static,
    ) -> Self {
        profile::forward(name);
        let track = mode::is_grad_enabled() && inputs.iter().any(|t| t.requires_grad());
        let node = if track {
            Some(Node::op(GradFn::new(name, &inputs, backward)))
        } else {
            None
        };
        Self::build(data, shape, node)
    }

    /// True when this tensor takes part in gradient tracking (a leaf made by [`Tensor::with_grad`] or an op
    /// result with such an input).
    pub fn requires_grad(&self) -> bool {
        self.inner.node.is_some()
    }

    /// Returns a leaf that shares this tensor's data and records gradients (they accumulate in
    /// [`Tensor::grad`]).
    pub fn with_grad(&self) -> Self {
        Self::build(
            self.inner.data.clone(),
            self.inner.shape.clone(),
            Some(Node::leaf()),
        )
    }

    /// Returns a tensor sharing this data with no graph history.
    pub fn detach(&self) -> Self {
        Self::build(self.inner.data.clone(), self.inner.shape.clone(), None)
    }

    /// A unique id of this tensor value (used by the graph).
    pub fn id(&self) -> u64 {
        self.inner.id
    }

    /// Live handles to this value, including those held by recorded graph nodes (for memory debugging).
    pub fn handle_count(&self) -> usize {
        Arc::strong_count(&self.inner)
    }

    /// The shape.
    pub fn shape(&self) -> &[usize] {
        &self.inner.shape
    }

    /// The number of dimensions.
    pub fn rank(&self) -> usize {
        self.inner.shape.len()
    }

    /// The size of dimension `axis` (negative counts from the end).
    pub fn dim(&self, axis: isize) -> usize {
        self.inner.shape[shape::norm_axis(axis, self.rank())]
    }

    /// Number of elements.
    pub fn numel(&self) -> usize {
        self.inner.data.len()
    }

    /// The elements in row-major order.
    pub fn data(&self) -> &[T] {
        &self.inner.data
    }

    /// The shared buffer (for zero-copy views).
    pub(crate) fn data_arc(&self) -> Arc<Vec<T>> {
        self.inner.data.clone()
    }

    /// The elements, moved out when this handle is their only owner, copied otherwise.
    pub(crate) fn into_vec(self) -> Vec<T> {
        match Arc::try_unwrap(self.inner) {
            Ok(inner) => Arc::try_unwrap(inner.data).unwrap_or_else(|d| d.to_vec()),
            Err(shared) => shared.data.to_vec(),
        }
    }

    /// A copy of the elements.
    pub fn to_vec(&self) -> Vec<T> {
        self.inner.data.to_vec()
    }

    /// The elements as f64.
    pub fn to_f64_vec(&self) -> Vec<f64> {
        self.inner.data.iter().map(|v| v.as_f64()).collect()
    }

    /// The single value of a one-element tensor.
    pub fn item(&self) -> T {
        assert_eq!(
            self.numel(),
            1,
            "item() on a tensor of shape {:?}",
            self.shape()
        );
        self.inner.data[0]
    }

    /// The element at a multi-index.
    pub fn at(&self, idx: &[usize]) -> T {
        assert_eq!(idx.len(), self.rank(), "index rank mismatch");
        let st = shape::strides(self.shape());
        let off: usize = idx
            .iter()
            .zip(&st)
            .zip(self.shape())
            .map(|((&i, &s), &d)| {
                assert!(i < d, "index {idx:?} out of bounds for {:?}", self.shape());
                i * s
            })
            .sum();
        self.inner.data[off]
    }

    /// The accumulated gradient of a leaf, if backward has reached it.
    pub fn grad(&self) -> Option<Tensor<T>> {
        self.inner
            .node
            .as_ref()
            .and_then(|n| n.grad.lock().unwrap().clone())
    }

    /// Replaces the accumulated gradient of a leaf (gradient clipping); no effect on tensors without a graph.
    pub fn set_grad(&self, g: Tensor<T>) {
        assert_eq!(g.shape(), self.shape(), "set_grad: shape mismatch");
        if let Some(n) = &self.inner.node {
            *n.grad.lock().unwrap() = Some(g.detach());
        }
    }

    /// Clears the accumulated gradient of a leaf.
    pub fn zero_grad(&self) {
        if let Some(n) = &self.inner.node {
            *n.grad.lock().unwrap() = None;
        }
    }

    /// Converts to another element type (f32 <-> f64). The result is detached: graphs do not cross types.
    pub fn cast<U: Float>(&self) -> Tensor<U> {
        Tensor::<U>::from_vec(
            self.data()
                .iter()
                .map(|v| U::from_f64(v.as_f64()))
                .collect(),
            self.shape(),
        )
    }

    /// True when both tensors have the same shape and bit-identical elements.
    pub fn bit_eq(&self, other: &Tensor<T>) -> bool {
        self.shape() == other.shape()
            && self
                .data()
                .iter()
                .zip(other.data())
                .all(|(a, b)| a.to_bits_u64() == b.to_bits_u64())
    }

    /// Largest absolute elementwise difference (shapes must match).
    pub fn max_abs_diff(&self, other: &Tensor<T>) -> f64 {
        assert_eq!(self.shape(), other.shape(), "max_abs_diff shape mismatch");
        self.data()
            .iter()
            .zip(other.data())
            .map(|(a, b)| (a.as_f64() - b.as_f64()).abs())
            .fold(0.0, f64::max)
    }
}
