//! Batch normalisation over (N, C, spatial...) maps, and the per-channel affine map that eval-mode BN reduces
//! to. Statistics are accumulated per channel in f64, in a fixed order. Raw (N, C, S) buffers; the graph ops
//! are in `ops::norm`.

use rayon::prelude::*;

use super::alloc::par_filled;
use super::gemm::as_f32;
use super::simd::Isa;
use crate::tensor::Float;

/// Batch statistics of a training-mode batch norm, for the running-stat update.
#[derive(Clone, Debug, PartialEq)]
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

/// y = x · a[c] + b[c] over a raw (N, C, S) buffer (eval-mode BN and the per-channel affine map).
pub fn channel_affine_forward<T: Float>(
    x: &[T],
    (_, c, s): (usize, usize, usize),
    a: &[T],
    b: &[T],
) -> Vec<T> {
    par_filled(x.len(), s, |pl, r: &mut [T]| {
        let ch = pl % c;
        let xp = &x[pl * s..(pl + 1) * s];
        r.iter_mut()
            .zip(xp)
            .for_each(|(o, &v)| *o = v * a[ch] + b[ch]);
    })
}

/// g · a[c] over a raw (N, C, S) buffer: the affine map's gradient to x.
pub fn channel_scale<T: Float>(g: &[T], (_, c, s): (usize, usize, usize), a: &[T]) -> Vec<T> {
    par_filled(g.len(), s, |pl, r: &mut [T]| {
        let ch = pl % c;
        r.iter_mut()
            .zip(&g[pl * s..(pl + 1) * s])
            .for_each(|(o, &v)| *o = v * a[ch]);
    })
}

/// Per channel, Σ over the batch and the positions of `f(i)` (i the flat index), in a fixed order.
pub fn per_channel_sum<T: Float>(
    (n, c, s): (usize, usize, usize),
    f: &(dyn Fn(usize) -> T + Sync),
) -> Vec<T> {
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
/// in a fixed order), then y (with `relu`, relu(y)).
pub fn batch_norm_train_forward<T: Float>(
    x: &[T],
    (n, c, s): (usize, usize, usize),
    gamma: &[T],
    beta: &[T],
    eps: f64,
    relu: bool,
) -> BatchNormForward<T> {
    let count = (n * s) as f64;
    let isa = Isa::current();
    let stats: Vec<(f64, f64)> = (0..c)
        .into_par_iter()
        .map(|ch| {
            let plane = |b: usize| &x[(b * c + ch) * s..(b * c + ch + 1) * s];
            let mut sum = 0.0;
            for b in 0..n {
                sum += LaneSum::Plain.over(plane(b), &[], isa).0;
            }
            let mean = sum / count;
            let mut sq = 0.0;
            for b in 0..n {
                sq += LaneSum::SquaredDeviation { mean }
                    .over(plane(b), &[], isa)
                    .0;
            }
            (mean, sq / count)
        })
        .collect();
    let mean: Vec<f64> = stats.iter().map(|s| s.0).collect();
    let var: Vec<f64> = stats.iter().map(|s| s.1).collect();
    let inv: Vec<f64> = var.iter().map(|v| 1.0 / (v + eps).sqrt()).collect();
    let y = par_filled(x.len(), s, |pl, yo: &mut [T]| {
        let xp = &x[pl * s..][..yo.len()];
        let ch = pl % c;
        let (m, iv, gm, bt) = (mean[ch], inv[ch], gamma[ch], beta[ch]);
        isa.run(
            #[inline(always)]
            move || {
                for (yo, &v) in yo.iter_mut().zip(xp) {
                    let y = normalised(v, m, iv) * gm + bt;
                    *yo = if !relu || y > T::zero() { y } else { T::zero() };
                }
            },
        )
    });
    BatchNormForward { y, mean, var, inv }
}

/// Partial sums per lane: element i goes to lane i mod [`LANES`], and the lanes are added pairwise at the end.
/// A fixed order (the same bits on every run and at any thread count, docs/architecture.md "Determinism
/// contract") that the compiler vectorises; one running sum is a chain of dependent f64 adds.
const LANES: usize = 8;

/// The lanes of a [`LANES`]-wide partial sum added in a fixed pairwise order.
#[inline(always)]
fn add_lanes(l: [f64; LANES]) -> f64 {
    ((l[0] + l[4]) + (l[2] + l[6])) + ((l[1] + l[5]) + (l[3] + l[7]))
}

/// The per-lane sums that the forward's statistics and the backward's (Σ g, Σ g·x̂) are made of: element i
/// goes to lane i mod [`LANES`], in order. For f32 on AVX-512 or AVX2 (as `isa` allows), the whole chunks of
/// [`LANES`] elements run in [`x86`]'s loops (8 f64 lanes in one register or two) and the tail lane by lane;
/// otherwise all of it in the generic [`lane_sum`] and [`lane_sum_with`]. The operations per lane are the same
/// (a conversion, then the adds and multiplies unfused), so the bits are too (docs/architecture.md "Wide
/// elementwise loops").
#[derive(Clone, Copy)]
enum LaneSum {
    /// Σ a[i].
    Plain,
    /// Σ (a[i] − mean)².
    SquaredDeviation { mean: f64 },
    /// (Σ a'[i], Σ a'[i]·x̂[i]) with x̂ = [`normalised`] b[i], and a' = a, or with `relu` = Some((γ, β)) a
    /// where x̂·γ + β > 0 and 0 elsewhere ([`kept_where_positive`]).
    WithNormalised {
        mean: f64,
        inv: f64,
        relu: Option<(f64, f64)>,
    },
}

impl LaneSum {
    /// One lane's term for element a (and b).
    #[inline(always)]
    fn term<T: Float>(self, a: T, b: T) -> (f64, f64) {
        let v = a.as_f64();
        match self {
            LaneSum::Plain => (v, 0.0),
            LaneSum::SquaredDeviation { mean } => ((v - mean) * (v - mean), 0.0),
            LaneSum::WithNormalised { mean, inv, relu } => {
                let xh = normalised(b, mean, inv);
                let v = match relu {
                    Some((gm, bt)) => {
                        kept_where_positive(a, xh, T::from_f64(gm), T::from_f64(bt)).as_f64()
                    }
                    None => v,
                };
                (v, v * xh.as_f64())
            }
        }
    }

    /// The lane sums over a (and b, of a's length, for [`LaneSum::WithNormalised`]), each lane pair added.
    fn over<T: Float>(self, a: &[T], b: &[T], isa: Isa) -> (f64, f64) {
        #[cfg(target_arch = "x86_64")]
        if let (Some(a32), Some(b32)) = (as_f32(a), as_f32(b))
            && isa != Isa::Baseline
            && isa.is_supported()
        {
            let whole = a.len() / LANES * LANES;
            // SAFETY: the instruction set is supported (checked just above); the kernel reads a32's whole
            // chunks and, for WithNormalised, as many elements of b32, which the callers give a's length.
            let (mut s0, mut s1) = unsafe {
                match isa {
                    Isa::Avx512 => x86::lane_sums_avx512(self, &a32[..whole], b32),
                    _ => x86::lane_sums_avx2(self, &a32[..whole], b32),
                }
            };
            for i in whole..a.len() {
                let t = self.term(a[i], *b.get(i).unwrap_or(&a[i]));
                s0[i % LANES] += t.0;
                s1[i % LANES] += t.1;
            }
            return (add_lanes(s0), add_lanes(s1));
        }
        match self {
            LaneSum::Plain => (lane_sum(a, |v| v), 0.0),
            LaneSum::SquaredDeviation { mean } => (lane_sum(a, |v| (v - mean) * (v - mean)), 0.0),
            LaneSum::WithNormalised { mean, inv, relu } => lane_sum_with(a, b, |a, b| {
                let xh = normalised(b, mean, inv);
                match relu {
                    Some((gm, bt)) => (
                        kept_where_positive(a, xh, T::from_f64(gm), T::from_f64(bt)),
                        xh,
                    ),
                    None => (a, xh),
                }
            }),
        }
    }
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

/// (Σ u[i], Σ u[i]·w[i]) in f64, each in [`LANES`] partial sums, where (u[i], w[i]) = f(a[i], b[i]).
fn lane_sum_with<T: Float>(a: &[T], b: &[T], f: impl Fn(T, T) -> (T, T)) -> (f64, f64) {
    let (mut sa, mut sab) = ([0.0f64; LANES], [0.0f64; LANES]);
    let (mut ca, mut cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    for (x, y) in (&mut ca).zip(&mut cb) {
        for l in 0..LANES {
            let (u, w) = f(x[l], y[l]);
            let v = u.as_f64();
            sa[l] += v;
            sab[l] += v * w.as_f64();
        }
    }
    for (l, (x, y)) in ca.remainder().iter().zip(cb.remainder()).enumerate() {
        let (u, w) = f(*x, *y);
        let v = u.as_f64();
        sa[l] += v;
        sab[l] += v * w.as_f64();
    }
    (add_lanes(sa), add_lanes(sab))
}

/// g where the output x̂·γ + β of BN is positive, else 0: the ReLU's backward rule on BN's output,
/// recomputed with the forward's operations.
#[inline(always)]
fn kept_where_positive<T: Float>(g: T, xh: T, gamma: T, beta: T) -> T {
    if xh * gamma + beta > T::zero() {
        g
    } else {
        T::zero()
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{LANES, LaneSum};
    use std::arch::x86_64::*;

    /// [`LaneSum::over`]'s whole chunks on AVX-512 (`V` = one register of 8 f64 lanes) or AVX2 (`V` = two
    /// registers of 4): lane l of the registers is lane l of the generic sums. Written once for both
    /// instruction sets: `widen` takes 8 f32 (one ymm) to `V`, `narrow` rounds `V` to 8 f32; the ReLU's mask is
    /// made on those 8 f32 with ymm operations, which both sets have.
    macro_rules! lane_sums_kernel {
        ($name:ident, $feature:literal, $v:ty, $zero:expr, $widen:expr, $narrow:expr, $set1:expr,
         $add:expr, $sub:expr, $mul:expr, $store:expr) => {
            /// # Safety
            /// The CPU supports the target features; `a.len()` is a multiple of [`LANES`], and for
            /// [`LaneSum::WithNormalised`] `b` has at least `a.len()` elements.
            #[target_feature(enable = $feature)]
            pub unsafe fn $name(
                sum: LaneSum,
                a: &[f32],
                b: &[f32],
            ) -> ([f64; LANES], [f64; LANES]) {
                const { assert!(LANES == 8) };
                let (mut s0, mut s1): ($v, $v) = ($zero, $zero);
                // SAFETY (whole body): chunk i reads a[i..i + 8] (and b's) with i + 8 ≤ a.len() ≤ b.len().
                unsafe {
                    let raw = |p: &[f32], i: usize| _mm256_loadu_ps(p.as_ptr().add(i));
                    let load = |p: &[f32], i: usize| -> $v { $widen(raw(p, i)) };
                    match sum {
                        LaneSum::Plain => {
                            for i in (0..a.len()).step_by(LANES) {
                                s0 = $add(s0, load(a, i));
                            }
                        }
                        LaneSum::SquaredDeviation { mean } => {
                            let m: $v = $set1(mean);
                            for i in (0..a.len()).step_by(LANES) {
                                let d = $sub(load(a, i), m);
                                s0 = $add(s0, $mul(d, d));
                            }
                        }
                        LaneSum::WithNormalised { mean, inv, relu } => {
                            assert!(b.len() >= a.len(), "lane sums: b shorter than a");
                            let (m, iv): ($v, $v) = ($set1(mean), $set1(inv));
                            // normalised: (x − mean)·inv rounded to f32
                            let xh =
                                |i: usize| -> __m256 { $narrow($mul($sub(load(b, i), m), iv)) };
                            let mut add = |u: __m256, x: __m256| {
                                let (v, x) = ($widen(u), $widen(x));
                                s0 = $add(s0, v);
                                s1 = $add(s1, $mul(v, x));
                            };
                            match relu {
                                None => {
                                    for i in (0..a.len()).step_by(LANES) {
                                        add(raw(a, i), xh(i));
                                    }
                                }
                                Some((gm, bt)) => {
                                    let (gm, bt) =
                                        (_mm256_set1_ps(gm as f32), _mm256_set1_ps(bt as f32));
                                    for i in (0..a.len()).step_by(LANES) {
                                        let x = xh(i);
                                        // a where x̂·γ + β > 0 (not fused), +0 elsewhere
                                        let y = _mm256_add_ps(_mm256_mul_ps(x, gm), bt);
                                        let keep =
                                            _mm256_cmp_ps::<_CMP_GT_OQ>(y, _mm256_setzero_ps());
                                        add(_mm256_and_ps(raw(a, i), keep), x);
                                    }
                                }
                            }
                        }
                    }
                    let (mut o0, mut o1) = ([0.0f64; LANES], [0.0f64; LANES]);
                    $store(o0.as_mut_ptr(), s0);
                    $store(o1.as_mut_ptr(), s1);
                    (o0, o1)
                }
            }
        };
    }

    lane_sums_kernel!(
        lane_sums_avx512,
        "avx512f",
        __m512d,
        _mm512_setzero_pd(),
        |x: __m256| _mm512_cvtps_pd(x),
        |x: __m512d| _mm512_cvtpd_ps(x),
        _mm512_set1_pd,
        |x, y| _mm512_add_pd(x, y),
        |x, y| _mm512_sub_pd(x, y),
        |x, y| _mm512_mul_pd(x, y),
        |p: *mut f64, x| _mm512_storeu_pd(p, x)
    );

    lane_sums_kernel!(
        lane_sums_avx2,
        "avx2",
        [__m256d; 2],
        [_mm256_setzero_pd(); 2],
        |x: __m256| {
            [
                _mm256_cvtps_pd(_mm256_castps256_ps128(x)),
                _mm256_cvtps_pd(_mm256_extractf128_ps::<1>(x)),
            ]
        },
        |x: [__m256d; 2]| _mm256_set_m128(_mm256_cvtpd_ps(x[1]), _mm256_cvtpd_ps(x[0])),
        |v| [_mm256_set1_pd(v); 2],
        |x: [__m256d; 2], y: [__m256d; 2]| [_mm256_add_pd(x[0], y[0]), _mm256_add_pd(x[1], y[1])],
        |x: [__m256d; 2], y: [__m256d; 2]| [_mm256_sub_pd(x[0], y[0]), _mm256_sub_pd(x[1], y[1])],
        |x: [__m256d; 2], y: [__m256d; 2]| [_mm256_mul_pd(x[0], y[0]), _mm256_mul_pd(x[1], y[1])],
        |p: *mut f64, x: [__m256d; 2]| {
            _mm256_storeu_pd(p, x[0]);
            _mm256_storeu_pd(p.add(4), x[1]);
        }
    );
}

/// x̂ = (x − mean) · inv of one element, rounded to T: what the forward multiplies by γ and the backward
/// reads (recomputed there rather than stored).
#[inline(always)]
fn normalised<T: Float>(x: T, mean: f64, inv: f64) -> T {
    T::from_f64((x.as_f64() - mean) * inv)
}

/// Backward of training-mode batch norm on raw buffers, given the output gradient `g` and the input x with its
/// per-channel `mean` and `inv` (x̂ = [`normalised`] x): per channel (Σ g, Σ g·x̂) (the gradients of β and γ)
/// and, when `want_x`, dx = γ·inv/M · (M·g − Σ g − x̂ · Σ g·x̂) with M = N·S. With `relu` = Some(β) the op was
/// BN then ReLU: g is first kept only where x̂·γ + β > 0.
#[allow(clippy::too_many_arguments)]
pub fn batch_norm_train_backward<T: Float>(
    g: &[T],
    x: &[T],
    mean: &[f64],
    inv: &[f64],
    gamma: &[T],
    relu: Option<&[T]>,
    (n, c, s): (usize, usize, usize),
    want_x: bool,
) -> (Option<Vec<T>>, Vec<(f64, f64)>) {
    let isa = Isa::current();
    let sums: Vec<(f64, f64)> = (0..c)
        .into_par_iter()
        .map(|ch| {
            let (m, iv) = (mean[ch], inv[ch]);
            let relu = relu.map(|beta| (gamma[ch].as_f64(), beta[ch].as_f64()));
            let (mut sg, mut sgx) = (0.0, 0.0);
            for b in 0..n {
                let pl = (b * c + ch) * s..(b * c + ch + 1) * s;
                let (gp, xp) = (&g[pl.clone()], &x[pl]);
                let sum = LaneSum::WithNormalised {
                    mean: m,
                    inv: iv,
                    relu,
                };
                let (a, ax) = sum.over(gp, xp, isa);
                sg += a;
                sgx += ax;
            }
            (sg, sgx)
        })
        .collect();
    let gx = want_x.then(|| {
        let cnt = (n * s) as f64;
        par_filled(g.len(), s, |pl, r: &mut [T]| {
            let ch = pl % c;
            let ((sg, sgx), (m, iv)) = (sums[ch], (mean[ch], inv[ch]));
            let k = gamma[ch].as_f64() * iv / cnt;
            let (gp, xp) = (&g[pl * s..(pl + 1) * s], &x[pl * s..(pl + 1) * s]);
            let (gm, bt) = (gamma[ch], relu.map_or(T::zero(), |beta| beta[ch]));
            let masked = relu.is_some();
            isa.run(
                #[inline(always)]
                move || {
                    for ((r, &gv), &xv) in r.iter_mut().zip(gp).zip(xp) {
                        let xh = normalised(xv, m, iv);
                        let gv = if masked {
                            kept_where_positive(gv, xh, gm, bt)
                        } else {
                            gv
                        };
                        let v = cnt * gv.as_f64() - sg - xh.as_f64() * sgx;
                        *r = T::from_f64(k * v);
                    }
                },
            )
        })
    });
    (gx, sums)
}
