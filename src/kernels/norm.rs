//! Batch normalisation over (N, C, spatial...) maps, and the per-channel affine map that eval-mode BN reduces
//! to. Statistics are accumulated per channel in f64, in a fixed order.

use rayon::prelude::*;

use crate::tensor::{Float, Tensor};

/// Batch statistics of a training-mode batch norm, for the running-stat update.
#[derive(Clone, Debug)]
pub struct BatchStats {
    /// Per-channel mean.
    pub mean: Vec<f64>,
    /// Per-channel biased variance (used to normalise).
    pub var: Vec<f64>,
    /// Elements per channel (N · spatial).
    pub count: usize,
}

impl BatchStats {
    /// PyTorch's running-stat update: r = (1 - m) r + m · stat, using the unbiased variance n/(n-1).
    pub fn update_running(&self, running_mean: &mut [f64], running_var: &mut [f64], momentum: f64) {
        let unb = if self.count > 1 {
            self.count as f64 / (self.count - 1) as f64
        } else {
            1.0
        };
        for c in 0..self.mean.len() {
            running_mean[c] = (1.0 - momentum) * running_mean[c] + momentum * self.mean[c];
            running_var[c] = (1.0 - momentum) * running_var[c] + momentum * self.var[c] * unb;
        }
    }
}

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
        let mut y = vec![T::zero(); self.numel()];
        let x = self.data();
        y.par_chunks_mut(s.max(1)).enumerate().for_each(|(pl, r)| {
            let ch = pl % c;
            let xp = &x[pl * s..(pl + 1) * s];
            r.iter_mut()
                .zip(xp)
                .for_each(|(o, &v)| *o = v * a[ch] + b[ch]);
        });
        let xt = self.clone();
        Tensor::from_op(
            y,
            self.shape().to_vec(),
            "channel_affine",
            vec![self.clone(), scale.clone(), shift.clone()],
            move |g, needs| {
                let gd = g.data();
                let xd = xt.data();
                let gx = needs[0].then(|| {
                    let mut gx = vec![T::zero(); gd.len()];
                    gx.par_chunks_mut(s.max(1)).enumerate().for_each(|(pl, r)| {
                        let ch = pl % c;
                        r.iter_mut()
                            .zip(&gd[pl * s..(pl + 1) * s])
                            .for_each(|(o, &v)| *o = v * a[ch]);
                    });
                    Tensor::from_vec(gx, xt.shape())
                });
                let per_channel = |f: &(dyn Fn(usize) -> T + Sync)| -> Vec<T> {
                    (0..c)
                        .into_par_iter()
                        .map(|ch| {
                            let mut acc = T::zero();
                            for b in 0..n {
                                let pl = b * c + ch;
                                for i in 0..s {
                                    acc += f(pl * s + i);
                                }
                            }
                            acc
                        })
                        .collect()
                };
                let ga = needs[1].then(|| Tensor::from_vec(per_channel(&|i| gd[i] * xd[i]), &[c]));
                let gb = needs[2].then(|| Tensor::from_vec(per_channel(&|i| gd[i]), &[c]));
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
        let dims = dims(self);
        let (n, c, s) = dims;
        assert!(
            gamma.shape() == [c] && beta.shape() == [c],
            "batch_norm: gamma/beta must be ({c})"
        );
        assert!(n * s > 0, "batch_norm over an empty batch");
        let (gm, bt) = (gamma.to_vec(), beta.to_vec());
        let fwd = batch_norm_train_forward(self.data(), dims, &gm, &bt, eps);
        let shape = self.shape().to_vec();
        // x̂ is recomputed from x where the backward reads it, not stored (one pass over memory fewer)
        let (x, mean, inv) = (self.clone(), fwd.mean.clone(), fwd.inv.clone());
        let out = Tensor::from_op(
            fwd.y,
            shape.clone(),
            "batch_norm",
            vec![self.clone(), gamma.clone(), beta.clone()],
            move |g, needs| {
                let (gx, sums) =
                    batch_norm_train_backward(g.data(), x.data(), &mean, &inv, &gm, dims, needs[0]);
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

/// What the forward of training-mode batch norm computes (its backward reads x, the mean and `inv`).
pub struct BatchNormForward<T> {
    /// Output y = x̂ · γ + β, with x̂ = [`normalised`] x.
    pub y: Vec<T>,
    /// Per-channel batch mean.
    pub mean: Vec<f64>,
    /// Per-channel biased batch variance.
    pub var: Vec<f64>,
    /// Per-channel 1 / sqrt(var + ε).
    pub inv: Vec<f64>,
}

/// Forward of training-mode batch norm on a raw (N, C, S) buffer: statistics in f64 (two passes per channel,
/// in a fixed order), then y.
pub fn batch_norm_train_forward<T: Float>(
    x: &[T],
    (n, c, s): (usize, usize, usize),
    gamma: &[T],
    beta: &[T],
    eps: f64,
) -> BatchNormForward<T> {
    let count = (n * s) as f64;
    let stats: Vec<(f64, f64)> = (0..c)
        .into_par_iter()
        .map(|ch| {
            let plane = |b: usize| &x[(b * c + ch) * s..(b * c + ch + 1) * s];
            let sum: f64 = (0..n).map(|b| lane_sum(plane(b), |v| v)).sum();
            let mean = sum / count;
            let sq: f64 = (0..n)
                .map(|b| lane_sum(plane(b), |v| (v - mean).powi(2)))
                .sum();
            (mean, sq / count)
        })
        .collect();
    let mean: Vec<f64> = stats.iter().map(|s| s.0).collect();
    let var: Vec<f64> = stats.iter().map(|s| s.1).collect();
    let inv: Vec<f64> = var.iter().map(|v| 1.0 / (v + eps).sqrt()).collect();
    let mut y = vec![T::zero(); x.len()];
    y.par_chunks_mut(s.max(1))
        .zip(x.par_chunks(s.max(1)))
        .enumerate()
        .for_each(|(pl, (yo, xp))| {
            let ch = pl % c;
            let (m, iv) = (mean[ch], inv[ch]);
            for (yo, &v) in yo.iter_mut().zip(xp) {
                *yo = normalised(v, m, iv) * gamma[ch] + beta[ch];
            }
        });
    BatchNormForward { y, mean, var, inv }
}

/// Partial sums per lane: element i goes to lane i mod [`LANES`], and the lanes are added pairwise at the end.
/// A fixed order (the same bits on every run and at any thread count, docs/architecture.md "Determinism
/// contract") that the compiler vectorises; one running sum is a chain of dependent f64 adds.
const LANES: usize = 8;

/// The lanes of a [`LANES`]-wide partial sum added in a fixed pairwise order.
fn add_lanes(l: [f64; LANES]) -> f64 {
    ((l[0] + l[4]) + (l[2] + l[6])) + ((l[1] + l[5]) + (l[3] + l[7]))
}

/// Σ f(a[i]) in f64, in [`LANES`] partial sums.
fn lane_sum<T: Float>(a: &[T], f: impl Fn(f64) -> f64) -> f64 {
    let mut acc = [0.0f64; LANES];
    let mut chunks = a.chunks_exact(LANES);
    for ch in &mut chunks {
        for (l, v) in acc.iter_mut().zip(ch) {
            *l += f(v.as_f64());
        }
    }
    for (l, v) in acc.iter_mut().zip(chunks.remainder()) {
        *l += f(v.as_f64());
    }
    add_lanes(acc)
}

/// (Σ a[i], Σ a[i]·f(b[i])) in f64, each in [`LANES`] partial sums.
fn lane_sum_with<T: Float>(a: &[T], b: &[T], f: impl Fn(T) -> T) -> (f64, f64) {
    let (mut sa, mut sab) = ([0.0f64; LANES], [0.0f64; LANES]);
    let (mut ca, mut cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    for (x, y) in (&mut ca).zip(&mut cb) {
        for l in 0..LANES {
            let v = x[l].as_f64();
            sa[l] += v;
            sab[l] += v * f(y[l]).as_f64();
        }
    }
    for (l, (x, y)) in ca.remainder().iter().zip(cb.remainder()).enumerate() {
        let v = x.as_f64();
        sa[l] += v;
        sab[l] += v * f(*y).as_f64();
    }
    (add_lanes(sa), add_lanes(sab))
}

/// x̂ = (x − mean) · inv of one element, rounded to T: what the forward multiplies by γ and the backward
/// reads (recomputed there rather than stored).
#[inline(always)]
fn normalised<T: Float>(x: T, mean: f64, inv: f64) -> T {
    T::from_f64((x.as_f64() - mean) * inv)
}

/// Backward of training-mode batch norm on raw buffers, given the output gradient `g` and the input x with its
/// per-channel `mean` and `inv` (x̂ = [`normalised`] x): per channel (Σ g, Σ g·x̂) (the gradients of β and γ)
/// and, when `want_x`, dx = γ·inv/M · (M·g − Σ g − x̂ · Σ g·x̂) with M = N·S.
pub fn batch_norm_train_backward<T: Float>(
    g: &[T],
    x: &[T],
    mean: &[f64],
    inv: &[f64],
    gamma: &[T],
    (n, c, s): (usize, usize, usize),
    want_x: bool,
) -> (Option<Vec<T>>, Vec<(f64, f64)>) {
    let sums: Vec<(f64, f64)> = (0..c)
        .into_par_iter()
        .map(|ch| {
            let (m, iv) = (mean[ch], inv[ch]);
            let (mut sg, mut sgx) = (0.0, 0.0);
            for b in 0..n {
                let pl = (b * c + ch) * s..(b * c + ch + 1) * s;
                let (a, ax) = lane_sum_with(&g[pl.clone()], &x[pl], |v| normalised(v, m, iv));
                sg += a;
                sgx += ax;
            }
            (sg, sgx)
        })
        .collect();
    let gx = want_x.then(|| {
        let mut gx = vec![T::zero(); g.len()];
        let cnt = (n * s) as f64;
        gx.par_chunks_mut(s.max(1)).enumerate().for_each(|(pl, r)| {
            let ch = pl % c;
            let ((sg, sgx), (m, iv)) = (sums[ch], (mean[ch], inv[ch]));
            let k = gamma[ch].as_f64() * iv / cnt;
            let (gp, xp) = (&g[pl * s..(pl + 1) * s], &x[pl * s..(pl + 1) * s]);
            for ((r, &gv), &xv) in r.iter_mut().zip(gp).zip(xp) {
                let v = cnt * gv.as_f64() - sg - normalised(xv, m, iv).as_f64() * sgx;
                *r = T::from_f64(k * v);
            }
        });
        gx
    });
    (gx, sums)
}
