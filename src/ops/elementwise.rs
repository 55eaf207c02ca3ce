//! Elementwise ops: unary maps and broadcasting binary ops, each with its backward rule.

use rayon::prelude::*;

use super::{CHUNK, par_map, par_zip_map, par_zip3_map};
use crate::ops::broadcast::{expand_raw, sum_to_shape};
use crate::tensor::shape::broadcast_shapes;
use crate::tensor::{Float, Tensor};

/// Which values an elementwise op's backward rule reads, so that only those are kept for backward (the
/// others are passed to the rule as zero).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Reads {
    /// The (first) input.
    pub a: bool,
    /// The second input (binary ops).
    pub b: bool,
    /// The output.
    pub y: bool,
}

impl Reads {
    pub(crate) const NOTHING: Reads = Reads {
        a: false,
        b: false,
        y: false,
    };
    pub(crate) const INPUT: Reads = Reads {
        a: true,
        b: false,
        y: false,
    };
    pub(crate) const OUTPUT: Reads = Reads {
        a: false,
        b: false,
        y: true,
    };
    pub(crate) const BOTH_INPUTS: Reads = Reads {
        a: true,
        b: true,
        y: false,
    };
    pub(crate) const SECOND_AND_OUTPUT: Reads = Reads {
        a: false,
        b: true,
        y: true,
    };
    pub(crate) const ALL: Reads = Reads {
        a: true,
        b: true,
        y: true,
    };
}

/// `data` (shape `src`) broadcast to `dst`, borrowed when the shapes already agree.
fn expanded<'a, T: Float>(
    data: &'a [T],
    src: &[usize],
    dst: &[usize],
) -> std::borrow::Cow<'a, [T]> {
    if src == dst {
        std::borrow::Cow::Borrowed(data)
    } else {
        std::borrow::Cow::Owned(expand_raw(data, src, dst))
    }
}

impl<T: Float> Tensor<T> {
    /// Applies `f` elementwise; the backward rule is `g * df(x, y)`, where `df` reads only what `reads` says
    /// (unread arguments are zero and are not kept).
    pub(crate) fn unary_op(
        &self,
        name: &'static str,
        f: impl Fn(T) -> T + Sync,
        df: impl Fn(T, T) -> T + Sync + Send + 'static,
        reads: Reads,
    ) -> Tensor<T> {
        let ydata = std::sync::Arc::new(par_map(self.data(), f));
        let x = reads.a.then(|| self.clone());
        let yd = reads.y.then(|| ydata.clone());
        let shape = self.shape().to_vec();
        Tensor::from_op_shared(
            ydata,
            shape.clone(),
            name,
            vec![self.clone()],
            move |g, _| {
                let gx = match (&x, &yd) {
                    (None, None) => {
                        let c = df(T::zero(), T::zero());
                        if c == T::one() {
                            return vec![Some(g.clone())];
                        }
                        par_map(g.data(), |g| g * c)
                    }
                    (Some(x), None) => par_zip_map(g.data(), x.data(), |g, x| g * df(x, T::zero())),
                    (None, Some(y)) => par_zip_map(g.data(), y, |g, y| g * df(T::zero(), y)),
                    (Some(x), Some(y)) => {
                        par_zip3_map(g.data(), x.data(), y, |g, x, y| g * df(x, y))
                    }
                };
                vec![Some(Tensor::from_vec(gx, &shape))]
            },
        )
    }

    /// Broadcasting binary op `f(a, b)` with partial derivatives `da(a, b, y)` and `db(a, b, y)`, which read
    /// only what `reads` says (unread arguments are zero and are not kept; broadcast operands are expanded
    /// again in backward rather than kept expanded).
    pub(crate) fn binary_op(
        &self,
        other: &Tensor<T>,
        name: &'static str,
        f: impl Fn(T, T) -> T + Sync,
        da: impl Fn(T, T, T) -> T + Sync + Send + 'static,
        db: impl Fn(T, T, T) -> T + Sync + Send + 'static,
        reads: Reads,
    ) -> Tensor<T> {
        let out_shape = broadcast_shapes(self.shape(), other.shape()).unwrap_or_else(|| {
            panic!(
                "{name}: shapes {:?} and {:?} do not broadcast",
                self.shape(),
                other.shape()
            )
        });
        let y = {
            let av = expanded(self.data(), self.shape(), &out_shape);
            let bv = expanded(other.data(), other.shape(), &out_shape);
            std::sync::Arc::new(par_zip_map(&av, &bv, f))
        };
        let a = reads.a.then(|| self.clone());
        let b = reads.b.then(|| other.clone());
        let yd = reads.y.then(|| y.clone());
        let (sa, sb, os) = (
            self.shape().to_vec(),
            other.shape().to_vec(),
            out_shape.clone(),
        );
        Tensor::from_op_shared(
            y,
            out_shape,
            name,
            vec![self.clone(), other.clone()],
            move |g, needs| {
                let av = a.as_ref().map(|t| expanded(t.data(), t.shape(), &os));
                let bv = b.as_ref().map(|t| expanded(t.data(), t.shape(), &os));
                let at = |v: &Option<std::borrow::Cow<[T]>>, i: usize| {
                    v.as_ref().map_or(T::zero(), |v| v[i])
                };
                let grad_of = |d: &(dyn Fn(T, T, T) -> T + Sync), target: &[usize]| {
                    let full = if reads == Reads::NOTHING {
                        let c = d(T::zero(), T::zero(), T::zero());
                        if c == T::one() && target == &os[..] {
                            return g.clone();
                        }
                        par_map(g.data(), |g| g * c)
                    } else {
                        let mut full = vec![T::zero(); g.numel()];
                        let gd = g.data();
                        full.par_chunks_mut(CHUNK).enumerate().for_each(|(ci, o)| {
                            for (k, o) in o.iter_mut().enumerate() {
                                let i = ci * CHUNK + k;
                                let yv = yd.as_ref().map_or(T::zero(), |y| y[i]);
                                *o = gd[i] * d(at(&av, i), at(&bv, i), yv);
                            }
                        });
                        full
                    };
                    if target == &os[..] {
                        Tensor::from_vec(full, target)
                    } else {
                        Tensor::from_vec(sum_to_shape(&full, &os, target), target)
                    }
                };
                vec![
                    needs[0].then(|| grad_of(&da, &sa)),
                    needs[1].then(|| grad_of(&db, &sb)),
                ]
            },
        )
    }

    /// Elementwise sum with broadcasting.
    pub fn add(&self, o: &Tensor<T>) -> Tensor<T> {
        self.binary_op(
            o,
            "add",
            |a, b| a + b,
            |_, _, _| T::one(),
            |_, _, _| T::one(),
            Reads::NOTHING,
        )
    }
    /// Elementwise difference with broadcasting.
    pub fn sub(&self, o: &Tensor<T>) -> Tensor<T> {
        self.binary_op(
            o,
            "sub",
            |a, b| a - b,
            |_, _, _| T::one(),
            |_, _, _| -T::one(),
            Reads::NOTHING,
        )
    }
    /// Elementwise product with broadcasting.
    pub fn mul(&self, o: &Tensor<T>) -> Tensor<T> {
        self.binary_op(
            o,
            "mul",
            |a, b| a * b,
            |_, b, _| b,
            |a, _, _| a,
            Reads::BOTH_INPUTS,
        )
    }
    /// Elementwise quotient with broadcasting.
    pub fn div(&self, o: &Tensor<T>) -> Tensor<T> {
        self.binary_op(
            o,
            "div",
            |a, b| a / b,
            |_, b, _| T::one() / b,
            |_, b, y| -y / b,
            Reads::SECOND_AND_OUTPUT,
        )
    }
    /// Elementwise power `self^o` with broadcasting (d/do uses ln(self), so self should be positive there).
    pub fn pow(&self, o: &Tensor<T>) -> Tensor<T> {
        self.binary_op(
            o,
            "pow",
            |a, b| a.powf(b),
            |a, b, _| b * a.powf(b - T::one()),
            |a, _, y| y * a.ln(),
            Reads::ALL,
        )
    }
    /// Elementwise maximum; at ties the gradient is split evenly (as PyTorch `maximum`).
    pub fn maximum(&self, o: &Tensor<T>) -> Tensor<T> {
        let h = T::from_f64(0.5);
        self.binary_op(
            o,
            "maximum",
            |a, b| if a >= b { a } else { b },
            move |a, b, _| {
                if a > b {
                    T::one()
                } else if a == b {
                    h
                } else {
                    T::zero()
                }
            },
            move |a, b, _| {
                if b > a {
                    T::one()
                } else if a == b {
                    h
                } else {
                    T::zero()
                }
            },
            Reads::BOTH_INPUTS,
        )
    }
    /// Elementwise minimum; at ties the gradient is split evenly (as PyTorch `minimum`).
    pub fn minimum(&self, o: &Tensor<T>) -> Tensor<T> {
        let h = T::from_f64(0.5);
        self.binary_op(
            o,
            "minimum",
            |a, b| if a <= b { a } else { b },
            move |a, b, _| {
                if a < b {
                    T::one()
                } else if a == b {
                    h
                } else {
                    T::zero()
                }
            },
            move |a, b, _| {
                if b < a {
                    T::one()
                } else if a == b {
                    h
                } else {
                    T::zero()
                }
            },
            Reads::BOTH_INPUTS,
        )
    }

    /// Adds a constant.
    pub fn add_scalar(&self, c: f64) -> Tensor<T> {
        let c = T::from_f64(c);
        self.unary_op(
            "add_scalar",
            move |x| x + c,
            |_, _| T::one(),
            Reads::NOTHING,
        )
    }
    /// Multiplies by a constant.
    pub fn mul_scalar(&self, c: f64) -> Tensor<T> {
        let c = T::from_f64(c);
        self.unary_op("mul_scalar", move |x| x * c, move |_, _| c, Reads::NOTHING)
    }
    /// Raises to a constant power.
    pub fn powf(&self, p: f64) -> Tensor<T> {
        let pt = T::from_f64(p);
        self.unary_op(
            "powf",
            move |x| x.powf(pt),
            move |x, _| pt * x.powf(pt - T::one()),
            Reads::INPUT,
        )
    }
    /// Negation.
    pub fn neg(&self) -> Tensor<T> {
        self.unary_op("neg", |x| -x, |_, _| -T::one(), Reads::NOTHING)
    }
    /// e^x (results below the smallest normal number are zero, see [`exp_ftz`]).
    pub fn exp(&self) -> Tensor<T> {
        self.unary_op("exp", exp_ftz, |_, y| y, Reads::OUTPUT)
    }
    /// Natural logarithm.
    pub fn log(&self) -> Tensor<T> {
        self.unary_op("log", |x| x.ln(), |x, _| T::one() / x, Reads::INPUT)
    }
    /// Square root.
    pub fn sqrt(&self) -> Tensor<T> {
        self.unary_op(
            "sqrt",
            |x| x.sqrt(),
            |_, y| T::from_f64(0.5) / y,
            Reads::OUTPUT,
        )
    }
    /// Absolute value (gradient sign(x), 0 at 0).
    pub fn abs(&self) -> Tensor<T> {
        self.unary_op(
            "abs",
            |x| x.abs(),
            |x, _| {
                if x > T::zero() {
                    T::one()
                } else if x < T::zero() {
                    -T::one()
                } else {
                    T::zero()
                }
            },
            Reads::INPUT,
        )
    }
    /// max(x, 0) (gradient 0 at 0, as PyTorch).
    pub fn relu(&self) -> Tensor<T> {
        self.unary_op(
            "relu",
            |x| if x > T::zero() { x } else { T::zero() },
            // y > 0 exactly where x > 0, so the output (kept anyway by the next op) decides
            |_, y| if y > T::zero() { T::one() } else { T::zero() },
            Reads::OUTPUT,
        )
    }
    /// `relu(self + o)` for two tensors of one shape, in one pass: a residual block's join (docs/architecture.md
    /// "Eval-mode BN and ReLU in the conv's store", the residual join). The same values as `add` then `relu`,
    /// and the same gradient, `g` where the output is positive, for both inputs (computed once).
    pub fn add_relu(&self, o: &Tensor<T>) -> Tensor<T> {
        assert_eq!(
            self.shape(),
            o.shape(),
            "add_relu: shapes {:?} and {:?} differ",
            self.shape(),
            o.shape()
        );
        let relu = |s: T| if s > T::zero() { s } else { T::zero() };
        let y = std::sync::Arc::new(par_zip_map(self.data(), o.data(), |a, b| relu(a + b)));
        let kept = y.clone();
        Tensor::from_op_shared(
            y,
            self.shape().to_vec(),
            "add_relu",
            vec![self.clone(), o.clone()],
            move |g, needs| {
                if !needs[0] && !needs[1] {
                    return vec![None, None];
                }
                let m = par_zip_map(
                    g.data(),
                    &kept,
                    |g, y| if y > T::zero() { g } else { T::zero() },
                );
                let m = Tensor::from_vec(m, g.shape());
                vec![needs[0].then(|| m.clone()), needs[1].then_some(m)]
            },
        )
    }
    /// 1 / (1 + e^-x), computed stably.
    pub fn sigmoid(&self) -> Tensor<T> {
        self.unary_op("sigmoid", sigmoid, |_, y| y * (T::one() - y), Reads::OUTPUT)
    }
    /// Hyperbolic tangent.
    pub fn tanh(&self) -> Tensor<T> {
        self.unary_op("tanh", |x| x.tanh(), |_, y| T::one() - y * y, Reads::OUTPUT)
    }
    /// Sine.
    pub fn sin(&self) -> Tensor<T> {
        self.unary_op("sin", |x| x.sin(), |x, _| x.cos(), Reads::INPUT)
    }
    /// Cosine.
    pub fn cos(&self) -> Tensor<T> {
        self.unary_op("cos", |x| x.cos(), |x, _| -x.sin(), Reads::INPUT)
    }
    /// ln(1 + e^x), with PyTorch's threshold (x > 20 gives x).
    pub fn softplus(&self) -> Tensor<T> {
        let th = T::from_f64(20.0);
        self.unary_op(
            "softplus",
            move |x| {
                if x > th {
                    x
                } else {
                    x.max(T::zero()) + (-x.abs()).exp().ln_1p()
                }
            },
            move |x, _| if x > th { T::one() } else { sigmoid(x) },
            Reads::INPUT,
        )
    }
    /// Clamps to [lo, hi]; the gradient passes where lo <= x <= hi (as PyTorch).
    pub fn clamp(&self, lo: f64, hi: f64) -> Tensor<T> {
        let (l, h) = (T::from_f64(lo), T::from_f64(hi));
        self.unary_op(
            "clamp",
            move |x| {
                if x < l {
                    l
                } else if x > h {
                    h
                } else {
                    x
                }
            },
            move |x, _| {
                if x >= l && x <= h {
                    T::one()
                } else {
                    T::zero()
                }
            },
            Reads::INPUT,
        )
    }

    /// `cond != 0 ? a : b`, broadcasting all three; gradients flow to `a` and `b`, not to `cond`.
    pub fn where_cond(cond: &Tensor<T>, a: &Tensor<T>, b: &Tensor<T>) -> Tensor<T> {
        let s1 =
            broadcast_shapes(cond.shape(), a.shape()).expect("where: cond and a do not broadcast");
        let os = broadcast_shapes(&s1, b.shape()).expect("where: shapes do not broadcast");
        let c = expand_raw(cond.data(), cond.shape(), &os);
        let av = expand_raw(a.data(), a.shape(), &os);
        let bv = expand_raw(b.data(), b.shape(), &os);
        let y: Vec<T> = c
            .iter()
            .zip(av.iter().zip(&bv))
            .map(|(&c, (&x, &y))| if c != T::zero() { x } else { y })
            .collect();
        let (sa, sb, os2) = (a.shape().to_vec(), b.shape().to_vec(), os.clone());
        Tensor::from_op(
            y,
            os,
            "where",
            vec![a.clone(), b.clone()],
            move |g, needs| {
                let pick = |take_a: bool| {
                    g.data()
                        .iter()
                        .zip(&c)
                        .map(|(&g, &c)| {
                            if (c != T::zero()) == take_a {
                                g
                            } else {
                                T::zero()
                            }
                        })
                        .collect::<Vec<T>>()
                };
                vec![
                    needs[0].then(|| Tensor::from_vec(sum_to_shape(&pick(true), &os2, &sa), &sa)),
                    needs[1].then(|| Tensor::from_vec(sum_to_shape(&pick(false), &os2, &sb), &sb)),
                ]
            },
        )
    }

    /// A 0/1 mask of `self > o` (no gradient).
    pub fn gt_mask(&self, o: &Tensor<T>) -> Tensor<T> {
        let os =
            broadcast_shapes(self.shape(), o.shape()).expect("gt_mask: shapes do not broadcast");
        let a = expand_raw(self.data(), self.shape(), &os);
        let b = expand_raw(o.data(), o.shape(), &os);
        Tensor::from_vec(
            a.iter()
                .zip(&b)
                .map(|(x, y)| if x > y { T::one() } else { T::zero() })
                .collect(),
            &os,
        )
    }
}

/// e^x with results below the smallest normal number flushed to zero ([`Float::exp_ftz`]: an inline
/// polynomial in f32, libm in f64).
#[inline(always)]
pub fn exp_ftz<T: Float>(x: T) -> T {
    x.exp_ftz()
}

/// Numerically stable logistic function.
#[inline]
pub fn sigmoid<T: Float>(x: T) -> T {
    if x >= T::zero() {
        T::one() / (T::one() + exp_ftz(-x))
    } else {
        let e = exp_ftz(x);
        e / (T::one() + e)
    }
}
