//! Direct convolutions: the GEMM reads the zero-padded input, split into the stride's phases, in place as
//! shifted views, so no im2col row is made. Chosen where the output rows are whole vectors (`policy`).

use super::geom::ConvGeom;
use super::phases::{DirectGrid, Phases};
use super::policy::runs_direct;
use crate::kernels::alloc::par_zeroed;
use crate::kernels::gemm::{Kernel, Rhs, Shifted};
use crate::kernels::gemm::{Lhs, RowEpilogue, as_f32, gemm_par};
use crate::tensor::Float;

/// A convolution without im2col (docs/architecture.md "The packed GEMM", direct convolutions). The input is
/// zero-padded once and split into its stride's phases ([`Phases`]): output position (oz, oy, ox) reads, for
/// kernel offset (kz, ky, kx), padded position (oz·sz + kz, ...), which is phase (kz % sz, ...) at (oz + kz /
/// sz, ...). Row (c, kz, ky, kx) of the im2col matrix is then a shifted window of one phase, the same for every
/// output row, so the GEMM reads it in place ([`Shifted`]): one product per item, `rows` from
/// [`Phases::row_offset`] and the runs of a [`DirectGrid`]. Same sums in the same order as im2col, so the same
/// bits. None when the conv does not run direct ([`direct_applies`]) or T is not f32 on the packed kernel.
pub(super) fn conv_direct<T: Float>(
    x: &[T],
    lhs: &Lhs<T>,
    epi: RowEpilogue<T>,
    g: &ConvGeom,
) -> Option<Vec<T>> {
    let (kernel, x32) = (Kernel::detected()?, as_f32(x)?);
    if !runs_direct(g) || !lhs.is_packed() {
        return None;
    }
    let p = g.p_out();
    let grid = DirectGrid::new(g, kernel.nr());
    let shape = Phases::shape(g);
    let (rows, starts) = shape.windows(g, grid.rows_per_run);
    // the last run's dropped columns, and the half tile past it that a tile of one half reads, may reach past
    // the last item's channels (see Shifted)
    let reach = rows.iter().max().unwrap_or(&0)
        + starts.iter().max().unwrap_or(&0)
        + grid.run
        + kernel.nr() / 2;
    let slack = reach.saturating_sub(g.cin * shape.channel);
    let xq = shape.filled(x32, g, slack);
    let mut y = par_zeroed(g.n * g.cout * p);
    let par = gemm_par();
    // unless every column is kept, each item's product goes to `wide` (cout x columns) and is compacted
    let cols = grid.columns(g);
    let exact = grid.exact(g);
    let mut wide = vec![T::zero(); if exact { 0 } else { g.cout * cols }];
    for (b, yb) in y.chunks_exact_mut(g.cout * p).enumerate() {
        let src = Shifted {
            data: &xq.data[b * g.cin * xq.channel..],
            rows: &rows,
            run: grid.run,
            starts: &starts,
        };
        let c = if exact { &mut yb[..] } else { &mut wide[..] };
        lhs.mul_generated(cols, Rhs::Shifted(&src), c, cols, false, epi, par);
        if !exact {
            grid.compact(g, &wide, yb);
        }
    }
    Some(y)
}
