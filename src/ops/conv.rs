//! Convolutions as graph ops (`conv2d`, `conv3d` with an optional per-channel weight scale, bias and ReLU in
//! the GEMM's store, and `conv_transpose3d`) over the raw passes of `kernels::conv`, which picks the path
//! (im2col, direct, broadcast, patchwise) per shape and pass.

use rayon::prelude::*;

use crate::kernels::conv::{
    ConvGeom, channel_sums, conv_backward_data, conv_backward_weight, conv_forward,
    conv_forward_epilogue, scale_rows,
};
use crate::kernels::gemm::RowEpilogue;
use crate::ops::par_zip_map;
use crate::tensor::{Float, Tensor};

fn spatial3(shape: &[usize], rank: usize) -> [usize; 3] {
    match rank {
        2 => [1, shape[2], shape[3]],
        3 => [shape[2], shape[3], shape[4]],
        _ => unreachable!(),
    }
}

/// What a convolution applies to each output channel o in the GEMM's store: `relu?(conv(x, w·scale[o]) +
/// bias[o])`, each part optional (docs/architecture.md, "Eval-mode BN and ReLU in the conv's store").
#[derive(Clone, Copy)]
pub struct ConvEpilogue<'a, T: Float> {
    /// Per-output-channel factor on the weights (an eval-mode BN's γ / sqrt(rv + ε)), (Cout).
    pub scale: Option<&'a Tensor<T>>,
    /// Per-output-channel bias, (Cout).
    pub bias: Option<&'a Tensor<T>>,
    /// A ReLU on the result.
    pub relu: bool,
}

impl<'a, T: Float> ConvEpilogue<'a, T> {
    /// Only a bias (or nothing): a plain convolution.
    pub fn bias(bias: Option<&'a Tensor<T>>) -> Self {
        ConvEpilogue {
            scale: None,
            bias,
            relu: false,
        }
    }
}

impl<T: Float> Tensor<T> {
    #[allow(clippy::too_many_arguments)]
    fn conv_nd(
        &self,
        w: &Tensor<T>,
        epi: ConvEpilogue<T>,
        k: [usize; 3],
        stride: [usize; 3],
        pad: [usize; 3],
        rank: usize,
    ) -> Tensor<T> {
        assert_eq!(
            self.rank(),
            rank + 2,
            "conv{rank}d input must be (N, C, spatial...), got {:?}",
            self.shape()
        );
        assert_eq!(
            w.rank(),
            rank + 2,
            "conv{rank}d weight must be (Cout, Cin, k...), got {:?}",
            w.shape()
        );
        let (n, cin, cout) = (self.dim(0), self.dim(1), w.dim(0));
        assert_eq!(
            w.dim(1),
            cin,
            "conv: input has {cin} channels, weight expects {}",
            w.dim(1)
        );
        let g = ConvGeom::new(n, cin, cout, spatial3(self.shape(), rank), k, stride, pad);
        for (what, t) in [("bias", epi.bias), ("scale", epi.scale)] {
            if let Some(t) = t {
                assert_eq!(t.shape(), [cout], "conv {what} must be (Cout)");
            }
        }
        // the weights the GEMM multiplies by: w·scale[o] (kept for dX), or w itself
        let scaled = epi.scale.map(|s| scale_rows(w.data(), s.data()));
        let store = RowEpilogue {
            bias: epi.bias.map(|b| b.data()),
            relu: epi.relu,
        };
        let weights = scaled.as_deref().unwrap_or(w.data());
        let y = std::sync::Arc::new(conv_forward_epilogue(self.data(), weights, store, &g));
        let mut oshape = vec![n, cout];
        oshape.extend_from_slice(&g.outs[3 - rank..]);
        // inputs: x, w, then the bias and the scale when present
        let mut inputs = vec![self.clone(), w.clone()];
        inputs.extend(epi.bias.cloned());
        inputs.extend(epi.scale.cloned());
        let (has_bias, scale) = (epi.bias.is_some(), epi.scale.map(|s| s.to_vec()));
        let (x, wt) = (self.clone(), w.clone());
        let kept = epi.relu.then(|| y.clone());
        Tensor::from_op_shared(
            y,
            oshape,
            if rank == 2 { "conv2d" } else { "conv3d" },
            inputs,
            move |gy, needs| {
                // through the ReLU: the gradient where the output is positive (as `relu`'s backward)
                let masked = kept.map(|y| {
                    let m = par_zip_map(
                        gy.data(),
                        &y,
                        |g, y| if y > T::zero() { g } else { T::zero() },
                    );
                    Tensor::from_vec(m, gy.shape())
                });
                let gy = masked.as_ref().unwrap_or(gy);
                let weights = scaled.as_deref().unwrap_or(wt.data());
                let dx = needs[0].then(|| {
                    Tensor::from_vec(conv_backward_data(gy.data(), weights, &g), x.shape())
                });
                // the gradient of the weights the GEMM used; of w and scale through w·scale[o]
                let (need_w, need_s) = (needs[1], scale.is_some() && needs[needs.len() - 1]);
                let mut dws =
                    (need_w || need_s).then(|| conv_backward_weight(x.data(), gy.data(), &g));
                let kd = g.kdim();
                let dw = need_w.then(|| {
                    // without a scale the GEMM's weight gradient is w's own: moved, not copied
                    let d = match &scale {
                        Some(s) => scale_rows(dws.as_deref().expect("computed above"), s),
                        None => dws.take().expect("computed above"),
                    };
                    Tensor::from_vec(d, wt.shape())
                });
                let mut r = vec![dx, dw];
                if has_bias {
                    r.push(needs[2].then(|| {
                        Tensor::from_vec(channel_sums(gy.data(), g.n, g.cout, g.p_out()), &[g.cout])
                    }));
                }
                if scale.is_some() {
                    r.push(need_s.then(|| {
                        let (d, w) = (dws.as_deref().expect("computed above"), wt.data());
                        let ds = (0..g.cout)
                            .map(|o| (o * kd..(o + 1) * kd).fold(T::zero(), |a, i| a + w[i] * d[i]))
                            .collect();
                        Tensor::from_vec(ds, &[g.cout])
                    }));
                }
                r
            },
        )
    }

    /// 2D convolution (PyTorch `conv2d`, no dilation/groups): x (N, Cin, H, W), w (Cout, Cin, kh, kw).
    pub fn conv2d(
        &self,
        w: &Tensor<T>,
        bias: Option<&Tensor<T>>,
        stride: [usize; 2],
        pad: [usize; 2],
    ) -> Tensor<T> {
        self.conv2d_with(w, ConvEpilogue::bias(bias), stride, pad)
    }

    /// [`Tensor::conv2d`] with a per-channel weight scale, bias and ReLU applied in one pass, in the GEMM's
    /// store ([`ConvEpilogue`]); backward masks the output gradient once.
    pub fn conv2d_with(
        &self,
        w: &Tensor<T>,
        epi: ConvEpilogue<T>,
        stride: [usize; 2],
        pad: [usize; 2],
    ) -> Tensor<T> {
        self.conv_nd(
            w,
            epi,
            [1, w.dim(2), w.dim(3)],
            [1, stride[0], stride[1]],
            [0, pad[0], pad[1]],
            2,
        )
    }

    /// 3D convolution: x (N, Cin, D, H, W), w (Cout, Cin, kd, kh, kw).
    pub fn conv3d(
        &self,
        w: &Tensor<T>,
        bias: Option<&Tensor<T>>,
        stride: [usize; 3],
        pad: [usize; 3],
    ) -> Tensor<T> {
        self.conv3d_with(w, ConvEpilogue::bias(bias), stride, pad)
    }

    /// [`Tensor::conv3d`] with a [`ConvEpilogue`], as [`Tensor::conv2d_with`].
    pub fn conv3d_with(
        &self,
        w: &Tensor<T>,
        epi: ConvEpilogue<T>,
        stride: [usize; 3],
        pad: [usize; 3],
    ) -> Tensor<T> {
        self.conv_nd(w, epi, [w.dim(2), w.dim(3), w.dim(4)], stride, pad, 3)
    }

    /// 3D transposed convolution (PyTorch `conv_transpose3d`): x (N, Cin, D, H, W), w (Cin, Cout, kd, kh, kw);
    /// output size (n - 1)·s - 2p + k + output_padding. Computed as the adjoint of the matching convolution.
    pub fn conv_transpose3d(
        &self,
        w: &Tensor<T>,
        bias: Option<&Tensor<T>>,
        stride: [usize; 3],
        pad: [usize; 3],
        output_padding: [usize; 3],
    ) -> Tensor<T> {
        assert_eq!(
            self.rank(),
            5,
            "conv_transpose3d input must be (N, C, D, H, W)"
        );
        assert_eq!(
            w.rank(),
            5,
            "conv_transpose3d weight must be (Cin, Cout, kd, kh, kw)"
        );
        let (n, cin_t, cout_t) = (self.dim(0), self.dim(1), w.dim(1));
        assert_eq!(
            w.dim(0),
            cin_t,
            "conv_transpose3d: input has {cin_t} channels, weight expects {}",
            w.dim(0)
        );
        let k = [w.dim(2), w.dim(3), w.dim(4)];
        let ins_t = [self.dim(2), self.dim(3), self.dim(4)];
        let mut outs_t = [0; 3];
        for i in 0..3 {
            assert!(
                output_padding[i] < stride[i].max(1),
                "output_padding must be smaller than stride"
            );
            outs_t[i] = (ins_t[i] - 1) * stride[i] + k[i] + output_padding[i] - 2 * pad[i];
        }
        // the convolution that maps the transposed output back to the transposed input
        let g = ConvGeom::new(n, cout_t, cin_t, outs_t, k, stride, pad);
        assert_eq!(g.outs, ins_t, "conv_transpose3d geometry mismatch");
        let mut y = conv_backward_data(self.data(), w.data(), &g);
        let pt = g.p_in();
        if let Some(b) = bias {
            assert_eq!(b.shape(), [cout_t], "conv_transpose3d bias must be (Cout)");
            y.par_chunks_mut(pt).enumerate().for_each(|(i, r)| {
                let bv = b.data()[i % cout_t];
                r.iter_mut().for_each(|v| *v += bv);
            });
        }
        let oshape = vec![n, cout_t, outs_t[0], outs_t[1], outs_t[2]];
        let mut inputs = vec![self.clone(), w.clone()];
        inputs.extend(bias.cloned());
        let (x, wt) = (self.clone(), w.clone());
        Tensor::from_op(y, oshape, "conv_transpose3d", inputs, move |gy, needs| {
            let dx = needs[0]
                .then(|| Tensor::from_vec(conv_forward(gy.data(), wt.data(), None, &g), x.shape()));
            let dw = needs[1].then(|| {
                Tensor::from_vec(conv_backward_weight(gy.data(), x.data(), &g), wt.shape())
            });
            let mut r = vec![dx, dw];
            if needs.len() == 3 {
                r.push(
                    needs[2].then(|| {
                        Tensor::from_vec(channel_sums(gy.data(), n, cout_t, pt), &[cout_t])
                    }),
                );
            }
            r
        })
    }
}
