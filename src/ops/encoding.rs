//! The sinusoidal position encoding of NeRF and PEOM as one op (docs/reference.md, "NeRF MLP"):
//! x (N, D) -> [x, sin(2^k x_j), sin(2^k x_j + π/2)] (N, D + 2·D·L), the sine and cosine blocks k-major
//! (index k·D + j). The frequencies are exact powers of two, so sin/cos(2^k x) come from one f64 sin/cos of x by
//! the double-angle recurrence (error ~2^k·1e-16, far below f32 resolution), instead of 2·D·L calls of `sinf`
//! on large arguments. Backward: d/dx_j = g_x + Σ_k 2^k (g_sin cos − g_cos sin).

use rayon::prelude::*;

use crate::tensor::{Float, Tensor};

/// sin(2^k a) and cos(2^k a) for k = 0..L, by doubling in f64.
fn doubling(a: f64, l: usize, s: &mut [f64], c: &mut [f64]) {
    let (mut sk, mut ck) = a.sin_cos();
    for k in 0..l {
        s[k] = sk;
        c[k] = ck;
        (sk, ck) = (2.0 * sk * ck, (ck - sk) * (ck + sk));
    }
}

const ROWS: usize = 256;

impl<T: Float> Tensor<T> {
    /// Sinusoidal encoding with `n_freq` frequencies 2^0..2^(L-1) of each column of a (N, D) tensor.
    pub fn sinusoidal_encoding(&self, n_freq: usize) -> Tensor<T> {
        assert_eq!(self.rank(), 2, "sinusoidal_encoding expects (N, D)");
        let (n, d) = (self.dim(0), self.dim(1));
        let l = n_freq;
        let w = d + 2 * d * l;
        let x = self.data();
        let mut out = vec![T::zero(); n * w];
        out.par_chunks_mut(ROWS * w)
            .enumerate()
            .for_each(|(ci, chunk)| {
                let (mut s, mut c) = (vec![0.0; l], vec![0.0; l]);
                for (ri, row) in chunk.chunks_mut(w).enumerate() {
                    let r = ci * ROWS + ri;
                    for j in 0..d {
                        let xv = x[r * d + j];
                        row[j] = xv;
                        doubling(xv.as_f64(), l, &mut s, &mut c);
                        for k in 0..l {
                            row[d + k * d + j] = T::from_f64(s[k]);
                            row[d + d * l + k * d + j] = T::from_f64(c[k]);
                        }
                    }
                }
            });
        let xin = self.clone();
        Tensor::from_op(
            out,
            vec![n, w],
            "sinusoidal_encoding",
            vec![self.clone()],
            move |g, _| {
                let (gd, x) = (g.data(), xin.data());
                let mut gx = vec![T::zero(); n * d];
                gx.par_chunks_mut(ROWS * d)
                    .enumerate()
                    .for_each(|(ci, chunk)| {
                        let (mut s, mut c) = (vec![0.0; l], vec![0.0; l]);
                        for (ri, grow) in chunk.chunks_mut(d).enumerate() {
                            let r = ci * ROWS + ri;
                            let gr = &gd[r * w..(r + 1) * w];
                            for j in 0..d {
                                doubling(x[r * d + j].as_f64(), l, &mut s, &mut c);
                                let mut acc = gr[j].as_f64();
                                for k in 0..l {
                                    let f = (1u64 << k) as f64;
                                    let gs = gr[d + k * d + j].as_f64();
                                    let gc = gr[d + d * l + k * d + j].as_f64();
                                    acc += f * (gs * c[k] - gc * s[k]);
                                }
                                grow[j] = T::from_f64(acc);
                            }
                        }
                    });
                vec![Some(Tensor::from_vec(gx, &[n, d]))]
            },
        )
    }
}
