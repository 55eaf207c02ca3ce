//! Matrix products on faer: matmul, batched matmul and linear layers.

use rayon::prelude::*;

use crate::kernels::gemm::{gemm, gemm_par};
use crate::tensor::{Float, Tensor};

/// Work below which batched products run one batch per thread (sequential GEMMs) instead of parallel GEMMs.
const SMALL_GEMM: usize = 1 << 18;

/// Batched row-major GEMM over `batch` independent products (b_stride 0 broadcasts the rhs).
#[allow(clippy::too_many_arguments)]
fn batched<T: Float>(
    batch: usize,
    m: usize,
    n: usize,
    k: usize,
    a: &[T],
    ta: bool,
    b: &[T],
    tb: bool,
    b_stride: usize,
) -> Vec<T> {
    let mut c = vec![T::zero(); batch * m * n];
    if m * n == 0 {
        return c;
    }
    if batch > 1 && m * n * k < SMALL_GEMM {
        c.par_chunks_mut(m * n).enumerate().for_each(|(i, ci)| {
            gemm(
                m,
                n,
                k,
                &a[i * m * k..(i + 1) * m * k],
                ta,
                &b[i * b_stride..i * b_stride + k * n],
                tb,
                ci,
                false,
                T::one(),
                faer::Par::Seq,
            );
        });
    } else {
        let par = gemm_par();
        for (i, ci) in c.chunks_mut(m * n).enumerate() {
            gemm(
                m,
                n,
                k,
                &a[i * m * k..(i + 1) * m * k],
                ta,
                &b[i * b_stride..i * b_stride + k * n],
                tb,
                ci,
                false,
                T::one(),
                par,
            );
        }
    }
    c
}

impl<T: Float> Tensor<T> {
    /// Matrix product: (m,k)·(k,n), or batched (...,m,k)·(...,k,n) with equal batch dims, or (...,m,k)·(k,n).
    pub fn matmul(&self, other: &Tensor<T>) -> Tensor<T> {
        assert!(
            self.rank() >= 2 && other.rank() >= 2,
            "matmul needs rank >= 2, got {:?} and {:?}",
            self.shape(),
            other.shape()
        );
        let (m, k) = (self.dim(-2), self.dim(-1));
        let (k2, n) = (other.dim(-2), other.dim(-1));
        assert_eq!(
            k,
            k2,
            "matmul: inner dims differ ({:?} x {:?})",
            self.shape(),
            other.shape()
        );
        let bdims = self.shape()[..self.rank() - 2].to_vec();
        let batch: usize = bdims.iter().product();
        let rhs_bcast = other.rank() == 2;
        if !rhs_bcast {
            assert_eq!(
                &other.shape()[..other.rank() - 2],
                &bdims[..],
                "matmul: batch dims differ"
            );
        }
        let bs = if rhs_bcast { 0 } else { k * n };
        let out = batched(batch, m, n, k, self.data(), false, other.data(), false, bs);
        let mut oshape = bdims.clone();
        oshape.extend([m, n]);
        let (a, b) = (self.clone(), other.clone());
        Tensor::from_op(
            out,
            oshape,
            "matmul",
            vec![self.clone(), other.clone()],
            move |g, needs| {
                let ga = needs[0].then(|| {
                    // dA = dC · B^T
                    Tensor::from_vec(
                        batched(batch, m, k, n, g.data(), false, b.data(), true, bs),
                        a.shape(),
                    )
                });
                let gb = needs[1].then(|| {
                    // dB = A^T · dC  (summed over the batch when B was broadcast)
                    if rhs_bcast {
                        let mut acc = vec![T::zero(); k * n];
                        // treat the batch as extra rows: (batch*m, k)^T · (batch*m, n)
                        gemm(
                            k,
                            n,
                            batch * m,
                            a.data(),
                            true,
                            g.data(),
                            false,
                            &mut acc,
                            false,
                            T::one(),
                            gemm_par(),
                        );
                        Tensor::from_vec(acc, b.shape())
                    } else {
                        // per batch: A_i^T (k x m) · dC_i (m x n)
                        let mut out = vec![T::zero(); batch * k * n];
                        out.par_chunks_mut(k * n).enumerate().for_each(|(i, ci)| {
                            gemm(
                                k,
                                n,
                                m,
                                &a.data()[i * m * k..(i + 1) * m * k],
                                true,
                                &g.data()[i * m * n..(i + 1) * m * n],
                                false,
                                ci,
                                false,
                                T::one(),
                                faer::Par::Seq,
                            );
                        });
                        Tensor::from_vec(out, b.shape())
                    }
                });
                vec![ga, gb]
            },
        )
    }

    /// Linear layer `y = x · wᵀ + b` for x (..., in), w (out, in), b (out) (PyTorch `nn.Linear` layout).
    pub fn linear(&self, w: &Tensor<T>, bias: Option<&Tensor<T>>) -> Tensor<T> {
        assert_eq!(w.rank(), 2, "linear weight must be (out, in)");
        let (nout, nin) = (w.dim(0), w.dim(1));
        assert_eq!(
            self.dim(-1),
            nin,
            "linear: input has {} features, weight expects {nin}",
            self.dim(-1)
        );
        let rows = self.numel() / nin.max(1);
        let mut out = vec![T::zero(); rows * nout];
        gemm(
            rows,
            nout,
            nin,
            self.data(),
            false,
            w.data(),
            true,
            &mut out,
            false,
            T::one(),
            gemm_par(),
        );
        if let Some(b) = bias {
            assert_eq!(b.shape(), [nout], "linear bias must be (out)");
            let bd = b.data();
            out.par_chunks_mut(nout)
                .for_each(|r| r.iter_mut().zip(bd).for_each(|(o, &b)| *o += b));
        }
        let mut oshape = self.shape().to_vec();
        *oshape.last_mut().unwrap() = nout;
        let (x, wt) = (self.clone(), w.clone());
        let mut inputs = vec![self.clone(), w.clone()];
        if let Some(b) = bias {
            inputs.push(b.clone());
        }
        Tensor::from_op(out, oshape, "linear", inputs, move |g, needs| {
            let gx = needs[0].then(|| {
                let mut d = vec![T::zero(); rows * nin];
                gemm(
                    rows,
                    nin,
                    nout,
                    g.data(),
                    false,
                    wt.data(),
                    false,
                    &mut d,
                    false,
                    T::one(),
                    gemm_par(),
                );
                Tensor::from_vec(d, x.shape())
            });
            let gw = needs[1].then(|| {
                let mut d = vec![T::zero(); nout * nin];
                gemm(
                    nout,
                    nin,
                    rows,
                    g.data(),
                    true,
                    x.data(),
                    false,
                    &mut d,
                    false,
                    T::one(),
                    gemm_par(),
                );
                Tensor::from_vec(d, wt.shape())
            });
            let mut res = vec![gx, gw];
            if needs.len() == 3 {
                res.push(needs[2].then(|| {
                    Tensor::from_vec(
                        crate::kernels::reduce::sum_axis_raw(g.data(), &[rows, nout], 0),
                        &[nout],
                    )
                }));
            }
            res
        })
    }
}
