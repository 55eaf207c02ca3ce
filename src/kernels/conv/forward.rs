//! The forward pass of a convolution: one entry point that takes the path `policy` picks.

use super::broadcast::conv_broadcast;
use super::chunks::{chunks, single};
use super::col2im::{mul_im2col, scatter_columns, scatter_segments};
use super::direct::conv_direct;
use super::geom::ConvGeom;
use super::im2col::{PhasedChunks, tap_order};
use super::patchwise::patches;
use crate::kernels::alloc::par_zeroed;
use crate::kernels::gemm::ChannelPanels;
use crate::kernels::gemm::{Lhs, Operand, RowEpilogue, as_f32, gemm_par};
use crate::tensor::Float;

/// Forward convolution: x (n, cin, p_in), w (cout, kdim), optional bias (cout) -> y (n, cout, p_out).
/// Y[:, chunk] = W · col(x) per column chunk, W packed once for all chunks, the bias added in the GEMM's store.
pub fn conv_forward<T: Float>(x: &[T], w: &[T], bias: Option<&[T]>, g: &ConvGeom) -> Vec<T> {
    conv_forward_epilogue(x, w, RowEpilogue::bias(bias), g)
}

/// [`conv_forward`] with `epi` (bias, ReLU) applied in the GEMM's store: `relu(W · col(x) + bias)` in one
/// pass (docs/architecture.md, "Eval-mode BN and ReLU in the conv's store").
pub fn conv_forward_epilogue<T: Float>(
    x: &[T],
    w: &[T],
    epi: RowEpilogue<T>,
    g: &ConvGeom,
) -> Vec<T> {
    let kd = g.kdim();
    assert_eq!(x.len(), g.n * g.cin * g.p_in(), "conv input size");
    assert_eq!(w.len(), g.cout * kd, "conv weight size");
    if let Some(g1) = g.patchwise() {
        return conv_forward_epilogue(&patches(x, g), w, epi, &g1);
    }
    if let Some(w32) = as_f32(w) {
        let panels = || ChannelPanels::from_items(w32, 1, g.cout, kd);
        if let Some(y) = conv_broadcast(x, panels, epi, g) {
            return y;
        }
    }
    conv_forward_lhs(x, &Lhs::new(Operand::rows(w, kd), g.cout, kd), epi, g)
}

/// [`conv_forward_epilogue`] with the weights already prepared as the product's left operand (cout x kdim).
pub(super) fn conv_forward_lhs<T: Float>(
    x: &[T],
    lhs: &Lhs<T>,
    epi: RowEpilogue<T>,
    g: &ConvGeom,
) -> Vec<T> {
    if let Some(y) = conv_direct(x, lhs, epi, g) {
        return y;
    }
    let (p, pin) = (g.p_out(), g.p_in());
    let mut y = par_zeroed(g.n * g.cout * p);
    let par = gemm_par();
    let tile = g.tile_cols::<T>();
    let plan = chunks(g, tile);
    let mut phased = PhasedChunks::new(x, g);
    let wide = plan.iter().map(|(w, _)| *w).max().unwrap_or(0);
    let mut col = Vec::new();
    let mut out = if plan.iter().any(|(_, s)| s.len() > 1) {
        vec![T::zero(); g.cout * wide]
    } else {
        Vec::new()
    };
    for (width, segs) in &plan {
        let width = *width;
        match single(segs) {
            Some(s) => {
                let yb = &mut y[s.b * g.cout * p + s.p0..(s.b + 1) * g.cout * p];
                if g.pointwise() {
                    let xb = &x[s.b * g.cin * pin + s.p0..(s.b + 1) * g.cin * pin];
                    lhs.mul(width, Operand::rows(xb, p), yb, p, false, epi, par);
                } else {
                    let ph = phased.get(g, segs);
                    mul_im2col(
                        lhs, x, g, segs, width, false, &mut col, yb, p, false, epi, None, ph,
                    );
                }
            }
            None => {
                let (c, ldc) = (&mut out[..], width);
                let order = tap_order(g, segs, x.len());
                let (o, ph) = (order.as_ref(), phased.get(g, segs));
                mul_im2col(
                    lhs, x, g, segs, width, false, &mut col, c, ldc, false, epi, o, ph,
                );
                match o {
                    Some(o) => scatter_columns(&out, g.cout, p, segs, o, width, &mut y),
                    None => scatter_segments(&out, g.cout, p, segs, width, &mut y),
                }
            }
        }
    }
    y
}
