//! Which path a convolution pass takes (docs/architecture.md "The packed GEMM"): direct, broadcast or
//! im2col, by the per-shape rules of `kernels::tuning` unless a thread override or an environment knob forces
//! one, and the im2col workspace budget.

use super::geom::ConvGeom;
use super::phases::DirectGrid;
use crate::kernels::gemm::Kernel;
use crate::kernels::gemm::gemm_par;
use crate::kernels::tuning::{
    self, BROADCAST_MAX_CHANNELS, BROADCAST_MAX_WIDE_POSITIONS, BROADCAST_MAX_WIDE_WEIGHTS,
    DIRECT_MAX_EXTRA, DIRECT_MIN_POSITIONS,
};

thread_local! {
    static DIRECT_OVERRIDE: std::cell::Cell<Option<bool>> = const { std::cell::Cell::new(None) };
}

/// Forces (`Some(true)`) or forbids (`Some(false)`) direct convolutions (`conv_direct`) for every conv
/// called from this thread that could run direct; `None` restores the rule of `direct_applies`. Tests
/// use it to compare the direct and im2col paths at any shape.
pub fn set_thread_direct_conv(on: Option<bool>) {
    DIRECT_OVERRIDE.with(|d| d.set(on));
}

/// Whether a conv runs direct: not pointwise, on the packed kernel (tile width `nr`), and, unless forced (by
/// [`set_thread_direct_conv`] or `GO_N3RDET_DIRECT_CONV`), at least [`DIRECT_MIN_POSITIONS`] output positions
/// per item, and either output rows of whole vectors (a multiple of NR/2 = 8 on AVX2, 16 on AVX-512: every
/// computed column is kept), or a 3D kernel at stride 1 whose [`DirectGrid`] computes at most
/// [`DIRECT_MAX_EXTRA`] more columns than outputs. Dropping columns paid for the 3D convs at stride 1 and not
/// for 2D or strided ones. Any stride (convs whose windows do not overlap never get here: they are pointwise
/// convs of their patches).
/// See docs/architecture.md "The packed GEMM" for what was measured.
pub(super) fn direct_applies(g: &ConvGeom, nr: usize) -> bool {
    let possible = !g.pointwise() && g.patchwise().is_none() && g.kdim() > 0 && g.p_out() > 0;
    possible
        && DIRECT_OVERRIDE
            .with(|d| d.get())
            .or_else(tuning::direct_conv_request)
            .unwrap_or_else(|| {
                let grid = DirectGrid::new(g, nr);
                let extra = grid.columns(g) - g.p_out();
                let volume_stride_1 = g.k[0] > 1 && g.stride == [1, 1, 1];
                g.p_out() >= DIRECT_MIN_POSITIONS
                    && (grid.exact(g)
                        || (volume_stride_1 && extra as f64 <= DIRECT_MAX_EXTRA * g.p_out() as f64))
            })
}

thread_local! {
    static BROADCAST_OVERRIDE: std::cell::Cell<Option<bool>> = const { std::cell::Cell::new(None) };
}

/// Forces (`Some(true)`) or forbids (`Some(false)`) broadcast convolutions (`conv_broadcast`) for every conv
/// called from this thread that could run as one; `None` restores the rule of `broadcast_applies`. Tests use
/// it to compare the broadcast and im2col paths at any shape.
pub fn set_thread_broadcast_conv(on: Option<bool>) {
    BROADCAST_OVERRIDE.with(|d| d.set(on));
}

/// Whether the f32 forward of this conv (and so the input gradient of a same-size one) runs as a broadcast
/// product on this CPU: the packed kernel is AVX-512, and `broadcast_applies` with the rule of
/// [`BROADCAST_MAX_CHANNELS`] and [`BROADCAST_MAX_WIDE_WEIGHTS`].
pub fn runs_broadcast(g: &ConvGeom) -> bool {
    let shape = g.stride == [1, 1, 1] || g.k[0] > 1;
    let wide = shape
        && g.cout * g.kdim() * 4 <= BROADCAST_MAX_WIDE_WEIGHTS
        && g.n * g.p_out() <= BROADCAST_MAX_WIDE_POSITIONS;
    broadcast_applies(g, g.cout <= BROADCAST_MAX_CHANNELS || wide)
}

/// Whether the weight gradient of this conv runs as a broadcast product on this CPU
/// ([`conv_backward_weight_broadcast`]): the packed kernel is AVX-512 and `broadcast_applies`, at every size
/// (docs/architecture.md "The packed GEMM", broadcast convolutions).
pub fn runs_broadcast_weight_gradient(g: &ConvGeom) -> bool {
    broadcast_applies(g, true)
}

/// Whether a conv runs as a broadcast product: on the AVX-512 kernel, not pointwise, and, unless forced (by
/// [`set_thread_broadcast_conv`] or `GO_N3RDET_BROADCAST_CONV`), where `rule` says.
pub(super) fn broadcast_applies(g: &ConvGeom, rule: bool) -> bool {
    let possible = Kernel::detected() == Some(Kernel::Avx512)
        && !g.pointwise()
        && g.patchwise().is_none()
        && g.kdim() > 0
        && g.p_out() > 0;
    possible
        && BROADCAST_OVERRIDE
            .with(|d| d.get())
            .or_else(tuning::broadcast_conv_request)
            .unwrap_or(rule)
}

/// Whether the f32 forward of this conv (and so the input gradient of a same-size one) runs direct on this
/// CPU: the packed kernel is in use and `direct_applies`.
pub fn runs_direct(g: &ConvGeom) -> bool {
    Kernel::detected().is_some_and(|k| direct_applies(g, k.nr()))
}

/// Whether products spread over the rayon pool (it has more than one thread).
pub(super) fn pool_is_parallel() -> bool {
    !matches!(gemm_par(), faer::Par::Seq)
}
