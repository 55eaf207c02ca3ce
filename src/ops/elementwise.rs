//! Elementwise ops: unary maps and broadcasting binary ops, each with its backward rule.

use rayon::prelude::*;

use super::{CHUNK, par_map, par_zip_map, par_zip3_map};
use crate::ops::reduce::sum_to_shape;
use crate::tensor::shape::{broadcast_shapes, broadcast_strides, for_each_strided, numel};
use crate::tensor::{Float, Tensor};

/// Materialises `data` (shape `src`) broadcast to shape `dst`.
pub(crate) fn expand_raw<T: Float>(data: &[T], src: &[usize], dst: &[usize]) -> Vec<T> {
    if src == dst {
        return data.to_vec();
    }
    let st = broadcast_strides(src, dst);
    let mut out = vec![T::zero(); numel(dst)];
    for_each_strided(dst, &st, |i, off| out[i] = data[off]);
    out
}

impl<T: Float> Tensor<T> {
    /// Applies `f` elementwise; the backward rule is `g * df(x, y)`.
    pub(crate) fn unary_op(
        &self,
        name: &'static str,
        f: impl Fn(T) -> T + Sync,
        df: impl Fn(T, T) -> T + Sync + Send + 'static,
    ) -> Tensor<T> {
        let y = par_map(self.data(), f);
        let x = self.clone();
        let shape = self.shape().to_vec();
        let ydata = std::sync::Arc::new(y);
        let yd = ydata.clone();
        Tensor::from_op_shared(ydata, shape, name, vec![self.clone()], move |g, _| {
            let gx = par_zip3_map(g.data(), x.data(), &yd, |g, x, y| g * df(x, y));
            vec![Some(Tensor::from_vec(gx, x.shape()))]
        })
    }

    /// Broadcasting binary op `f(a, b)` with partial derivatives `da(a, b, y)` and `db(a, b, y)`.
    pub(crate) fn binary_op(
        &self,
        other: &Tensor<T>,
        name: &'static str,
        f: impl Fn(T, T) -> T + Sync,
        da: impl Fn(T, T, T) -> T + Sync + Send + 'static,
        db: impl Fn(T, T, T) -> T + Sync + Send + 'static,
    ) -> Tensor<T> {
        let out_shape = broadcast_shapes(self.shape(), other.shape()).unwrap_or_else(|| {
            panic!(
                "{name}: shapes {:?} and {:?} do not broadcast",
                self.shape(),
                other.shape()
            )
        });
        let same = self.shape() == other.shape();
        let (ae, be) = if same {
            (None, None)
        } else {
            (
                Some(expand_raw(self.data(), self.shape(), &out_shape)),
                Some(expand_raw(other.data(), other.shape(), &out_shape)),
            )
        };
        let av = ae.as_deref().unwrap_or(self.data());
        let bv = be.as_deref().unwrap_or(other.data());
        let y = std::sync::Arc::new(par_zip_map(av, bv, f));
        let (a, b, yd, os) = (self.clone(), other.clone(), y.clone(), out_shape.clone());
        Tensor::from_op_shared(
            y,
            out_shape,
            name,
            vec![self.clone(), other.clone()],
            move |g, needs| {
                let av = ae.unwrap_or_else(|| a.to_vec());
                let bv = be.unwrap_or_else(|| b.to_vec());
                let grad_of = |d: &(dyn Fn(T, T, T) -> T + Sync), target: &[usize]| {
                    let mut full = vec![T::zero(); av.len()];
                    let gd = g.data();
                    full.par_chunks_mut(CHUNK).enumerate().for_each(|(ci, o)| {
                        for (k, o) in o.iter_mut().enumerate() {
                            let i = ci * CHUNK + k;
                            *o = gd[i] * d(av[i], bv[i], yd[i]);
                        }
                    });
                    Tensor::from_vec(sum_to_shape(&full, &os, target), target)
                };
                vec![
                    if needs[0] {
                        Some(grad_of(&da, a.shape()))
                    } else {
                        None
                    },
                    if needs[1] {
                        Some(grad_of(&db, b.shape()))
                    } else {
                        None
                    },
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
        )
    }
    /// Elementwise product with broadcasting.
    pub fn mul(&self, o: &Tensor<T>) -> Tensor<T> {
        self.binary_op(o, "mul", |a, b| a * b, |_, b, _| b, |a, _, _| a)
    }
    /// Elementwise quotient with broadcasting.
    pub fn div(&self, o: &Tensor<T>) -> Tensor<T> {
        self.binary_op(
            o,
            "div",
            |a, b| a / b,
            |_, b, _| T::one() / b,
            |_, b, y| -y / b,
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
        )
    }

    /// Adds a constant.
    pub fn add_scalar(&self, c: f64) -> Tensor<T> {
        let c = T::from_f64(c);
        self.unary_op("add_scalar", move |x| x + c, |_, _| T::one())
    }
    /// Multiplies by a constant.
    pub fn mul_scalar(&self, c: f64) -> Tensor<T> {
        let c = T::from_f64(c);
        self.unary_op("mul_scalar", move |x| x * c, move |_, _| c)
    }
    /// Raises to a constant power.
    pub fn powf(&self, p: f64) -> Tensor<T> {
        let pt = T::from_f64(p);
        self.unary_op(
            "powf",
            move |x| x.powf(pt),
            move |x, _| pt * x.powf(pt - T::one()),
        )
    }
    /// Negation.
    pub fn neg(&self) -> Tensor<T> {
        self.unary_op("neg", |x| -x, |_, _| -T::one())
    }
    /// e^x.
    pub fn exp(&self) -> Tensor<T> {
        self.unary_op("exp", |x| x.exp(), |_, y| y)
    }
    /// Natural logarithm.
    pub fn log(&self) -> Tensor<T> {
        self.unary_op("log", |x| x.ln(), |x, _| T::one() / x)
    }
    /// Square root.
    pub fn sqrt(&self) -> Tensor<T> {
        self.unary_op("sqrt", |x| x.sqrt(), |_, y| T::from_f64(0.5) / y)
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
        )
    }
    /// max(x, 0) (gradient 0 at 0, as PyTorch).
    pub fn relu(&self) -> Tensor<T> {
        self.unary_op(
            "relu",
            |x| if x > T::zero() { x } else { T::zero() },
            |x, _| if x > T::zero() { T::one() } else { T::zero() },
        )
    }
    /// 1 / (1 + e^-x), computed stably.
    pub fn sigmoid(&self) -> Tensor<T> {
        self.unary_op("sigmoid", sigmoid, |_, y| y * (T::one() - y))
    }
    /// Hyperbolic tangent.
    pub fn tanh(&self) -> Tensor<T> {
        self.unary_op("tanh", |x| x.tanh(), |_, y| T::one() - y * y)
    }
    /// Sine.
    pub fn sin(&self) -> Tensor<T> {
        self.unary_op("sin", |x| x.sin(), |x, _| x.cos())
    }
    /// Cosine.
    pub fn cos(&self) -> Tensor<T> {
        self.unary_op("cos", |x| x.cos(), |x, _| -x.sin())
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

/// Numerically stable logistic function.
#[inline]
pub fn sigmoid<T: Float>(x: T) -> T {
    if x >= T::zero() {
        T::one() / (T::one() + (-x).exp())
    } else {
        let e = x.exp();
        e / (T::one() + e)
    }
}
