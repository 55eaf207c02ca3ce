//! Convolutions as im2col + GEMM (2D is 3D with a depth of 1), and transposed convolutions as the adjoint of
//! the same geometry. See docs/architecture.md "The packed GEMM".
//!
//! The output columns of all batch items are cut into chunks (see `chunks`): an item's positions in tiles
//! when they are many, so that the im2col workspace (K = Cin·kd·kh·kw rows × chunk columns) stays below
//! [`IM2COL_BUDGET_BYTES`], or several whole items side by side when they are few. Forward:
//! Y[:, chunk] = W · col, W packed once per call, bias in the GEMM's store. Backward: dW += dY[:, chunk] · colᵀ
//! (chunks accumulate in a fixed order) and dX += col2im(Wᵀ · dY[:, chunk]) (col2im is parallel over input
//! planes, which are disjoint). Pointwise convs (1x1x1, stride 1, no padding) of one item skip im2col. In f32
//! on the packed kernel the im2col matrix is not stored: its rows are written straight into the GEMM's B
//! panels (docs/architecture.md "The packed GEMM", implicit im2col); a strided conv's rows are copied from its
//! input split into the stride's phases (`Phased`, strided im2col rows). Where the output rows are whole vectors
//! (a multiple of 8 on AVX2), the f32 forward does not make im2col rows at all: the GEMM reads them in place
//! from the zero-padded input split into the stride's phases (`conv_direct`, direct convolutions), and a
//! same-size conv's dX, a forward conv, does too.
//!
//! On the AVX-512 kernel a broadcast product comes before both (`conv_broadcast`, broadcast convolutions):
//! tiles of 12 output positions x 32 output channels, each position's input broadcast from the phase-split
//! input. It runs the forward (and the same-size dX) of convs of at most 128 output channels, the dX of strided
//! convs with at most 128 channels on both sides (one product per input phase,
//! `conv_backward_data_broadcast`), and every weight gradient (taps x channels tiles over all positions,
//! `conv_backward_weight_broadcast`).
//!
//! One idea a file: `policy` (which path a pass takes), `geom` (the geometry), `chunks` (how output columns are
//! cut), `im2col` (implicit im2col rows), `col2im` (the stored im2col path and its adjoint), `phases` (stride
//! phases and the direct grid), `direct`, `broadcast`, `patchwise` (the other paths), `forward` and `backward`
//! (the entry points). The graph ops over them are in `ops::conv`.

mod backward;
mod broadcast;
mod chunks;
mod col2im;
mod direct;
mod forward;
mod geom;
mod im2col;
mod patchwise;
mod phases;
mod policy;
#[cfg(test)]
mod tests;

pub use backward::{channel_sums, conv_backward_data, conv_backward_weight, scale_rows};
pub use forward::{conv_forward, conv_forward_epilogue};
pub use geom::{ConvGeom, IM2COL_BUDGET_BYTES, set_thread_im2col_budget};
pub use policy::{
    runs_broadcast, runs_broadcast_weight_gradient, runs_direct, set_thread_broadcast_conv,
    set_thread_direct_conv,
};
