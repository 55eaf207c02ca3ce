//! The backward passes of a convolution: the input gradient (a forward conv for same-size convs, the
//! broadcast or the im2col adjoint otherwise), the weight gradient, the bias gradient, and the weights scaled
//! per output channel.

use super::broadcast::{
    conv_backward_data_broadcast, conv_backward_weight_broadcast, conv_broadcast,
};
use super::chunks::{chunks, single};
use super::col2im::{col2im_add, gather_segments, mul_im2col};
use super::forward::{conv_forward, conv_forward_lhs};
use super::geom::ConvGeom;
use super::im2col::PhasedChunks;
use super::patchwise::{patches, unpatch};
use crate::kernels::alloc::par_zeroed;
use crate::kernels::gemm::{ChannelPanels, Kernel, PackedA};
use crate::kernels::gemm::{Lhs, Operand, RowEpilogue, as_f32, gemm_par, gemm_strided};
use crate::tensor::Float;
use rayon::prelude::*;

/// Input gradient of a convolution (also the forward of a transposed convolution): dy (n, cout, p_out) ->
/// dx (n, cin, p_in). dcol = Wᵀ · dY[:, chunk], added back by col2im; Wᵀ packed once. A stride-1 conv whose
/// output has its input's size is its own adjoint's shape: dX is then the forward conv of dY with the weights
/// transposed and flipped ([`flipped_transposed`]), with no col2im pass and no kdim-row column buffer.
pub fn conv_backward_data<T: Float>(dy: &[T], w: &[T], g: &ConvGeom) -> Vec<T> {
    let (p, pin, kd) = (g.p_out(), g.p_in(), g.kdim());
    assert_eq!(dy.len(), g.n * g.cout * p, "conv output-gradient size");
    if g.same_size() && !g.pointwise() {
        let adjoint = ConvGeom::new(g.n, g.cout, g.cin, g.ins, g.k, g.stride, g.pad);
        // on the packed kernel the adjoint's weights are packed straight from w, not stored first:
        // A[c][o·kk + r] = w[o][c][kk - 1 - r]
        if let (Some(kernel), Some(w32)) = (Kernel::detected(), as_f32(w)) {
            let kk = g.kk();
            let panels = || ChannelPanels::flipped(w32, g.cout, g.cin, kk);
            if let Some(dx) = conv_broadcast(dy, panels, RowEpilogue::NONE, &adjoint) {
                return dx;
            }
            let pa = PackedA::flipped_transposed(kernel, w32, g.cout, g.cin, kk);
            let lhs = Lhs::from_packed(pa);
            return conv_forward_lhs(dy, &lhs, RowEpilogue::NONE, &adjoint);
        }
        return conv_forward(dy, &flipped_transposed(w, g), None, &adjoint);
    }
    if let Some(g1) = g.patchwise() {
        return unpatch(&conv_backward_data(dy, w, &g1), g);
    }
    if let Some(dx) = conv_backward_data_broadcast(dy, w, g) {
        return dx;
    }
    let mut dx = par_zeroed(g.n * g.cin * pin);
    let par = gemm_par();
    let tile = g.tile_cols::<T>();
    let plan = chunks(g, tile);
    let wide = plan.iter().map(|(w, _)| *w).max().unwrap_or(0);
    let mut dcol = vec![T::zero(); kd * wide];
    let mut gathered = if plan.iter().any(|(_, s)| s.len() > 1) {
        vec![T::zero(); g.cout * wide]
    } else {
        Vec::new()
    };
    let lhs = Lhs::new(Operand::transposed(w, kd), kd, g.cout);
    for (width, segs) in &plan {
        let width = *width;
        let rhs = match single(segs) {
            Some(s) => {
                let dyb = &dy[s.b * g.cout * p + s.p0..(s.b + 1) * g.cout * p];
                if g.pointwise() {
                    // each input position is written by exactly one output column: no col2im
                    let dxb = &mut dx[s.b * g.cin * pin + s.p0..(s.b + 1) * g.cin * pin];
                    lhs.mul(
                        width,
                        Operand::rows(dyb, p),
                        dxb,
                        p,
                        false,
                        RowEpilogue::NONE,
                        par,
                    );
                    continue;
                }
                Operand::rows(dyb, p)
            }
            None => {
                gather_segments(dy, g.cout, p, segs, width, &mut gathered);
                Operand::rows(&gathered, width)
            }
        };
        lhs.mul(width, rhs, &mut dcol, width, false, RowEpilogue::NONE, par);
        col2im_add(&mut dcol, g, segs, width, &mut dx);
    }
    dx
}

/// The weights of a same-size, stride-1 conv's adjoint: `v[c][o][kk - 1 - r] = w[o][c][r]` (input and output
/// channels swapped, every spatial axis flipped; reversing the flat kernel offset r flips all three). With
/// padding p = (k - 1) / 2 on every axis, dX[c, i] = Σ_o Σ_r w[o, c, r] · dY[o, i - r + p] is the forward conv
/// of dY with v and the same padding.
fn flipped_transposed<T: Float>(w: &[T], g: &ConvGeom) -> Vec<T> {
    let kk = g.kk();
    let mut v = vec![T::zero(); w.len()];
    for o in 0..g.cout {
        for c in 0..g.cin {
            let src = &w[(o * g.cin + c) * kk..][..kk];
            let dst = &mut v[(c * g.cout + o) * kk..][..kk];
            dst.iter_mut()
                .zip(src.iter().rev())
                .for_each(|(d, &s)| *d = s);
        }
    }
    v
}

/// Weight gradient of a convolution: dW (cout, kdim) = Σ_chunks dY[:, chunk] · col(x)ᵀ, in a fixed order.
pub fn conv_backward_weight<T: Float>(x: &[T], dy: &[T], g: &ConvGeom) -> Vec<T> {
    if let Some(g1) = g.patchwise() {
        return conv_backward_weight(&patches(x, g), dy, &g1);
    }
    if let Some(dw) = conv_backward_weight_broadcast(x, dy, g) {
        return dw;
    }
    let (p, pin, kd) = (g.p_out(), g.p_in(), g.kdim());
    let mut dw = vec![T::zero(); g.cout * kd];
    let par = gemm_par();
    let tile = g.tile_cols::<T>();
    let plan = chunks(g, tile);
    let mut phased = PhasedChunks::new(x, g);
    let wide = plan.iter().map(|(w, _)| *w).max().unwrap_or(0);
    let mut col = Vec::new();
    let mut gathered = if plan.iter().any(|(_, s)| s.len() > 1) {
        vec![T::zero(); g.cout * wide]
    } else {
        Vec::new()
    };
    for (width, segs) in &plan {
        let width = *width;
        let dyc = match single(segs) {
            Some(s) => {
                let dyb = &dy[s.b * g.cout * p + s.p0..(s.b + 1) * g.cout * p];
                if g.pointwise() {
                    let xb = &x[s.b * g.cin * pin + s.p0..(s.b + 1) * g.cin * pin];
                    let (a, b) = (Operand::rows(dyb, p), Operand::transposed(xb, p));
                    gemm_strided(g.cout, kd, width, a, b, &mut dw, kd, true, None, par);
                    continue;
                }
                Operand::rows(dyb, p)
            }
            None => {
                gather_segments(dy, g.cout, p, segs, width, &mut gathered);
                Operand::rows(&gathered, width)
            }
        };
        let lhs = Lhs::new(dyc, g.cout, width);
        mul_im2col(
            &lhs,
            x,
            g,
            segs,
            width,
            true,
            &mut col,
            &mut dw,
            kd,
            true,
            RowEpilogue::NONE,
            None,
            phased.get(g, segs),
        );
    }
    dw
}

/// Per-channel sums of dy (n, c, p) -> (c), in a fixed order (the bias gradient).
pub fn channel_sums<T: Float>(dy: &[T], n: usize, c: usize, p: usize) -> Vec<T> {
    (0..c)
        .into_par_iter()
        .map(|ch| {
            let mut acc = T::zero();
            for b in 0..n {
                acc += dy[(b * c + ch) * p..(b * c + ch + 1) * p]
                    .iter()
                    .fold(T::zero(), |a, &v| a + v);
            }
            acc
        })
        .collect()
}

/// `w` (cout, kdim) with row o multiplied by `s[o]`, each row read once (ResNet-18's frozen-BN convs scale
/// 45 MB of weights every step; a copy then an in-place product read and wrote them twice).
pub fn scale_rows<T: Float>(w: &[T], s: &[T]) -> Vec<T> {
    let kd = (w.len() / s.len().max(1)).max(1);
    let mut out = vec![T::zero(); w.len()];
    out.par_chunks_mut(kd)
        .zip(w.par_chunks(kd).zip(s.par_iter()))
        .for_each(|(o, (r, &f))| o.iter_mut().zip(r).for_each(|(o, &v)| *o = v * f));
    out
}
