//! The stored im2col path: gathering and scattering the chunks' columns, the product with the packed weights,
//! and col2im, the adjoint that adds the columns back into the input gradient.

use super::chunks::{Run, Seg, run_span, runs};
use super::geom::{ConvGeom, kernel_offsets, same_size_span};
use super::im2col::{Im2col, Phased, TapOrder, zero_padding};
use crate::kernels::gemm::Rhs;
use crate::kernels::gemm::{Lhs, Operand, RowEpilogue, as_f32, gemm_par};
use crate::tensor::Float;
use rayon::prelude::*;

/// Adds the columns `dcol` (kdim × width) of the chunk's segments back into the input gradient `dx`
/// (n × cin × p_in).
///
/// For a conv as in [`same_size_span`], the entries of `dcol` that belong to the padding are first zeroed in
/// place (they are not needed), so that each row adds into dx as one contiguous shifted range.
pub(super) fn col2im_add<T: Float>(
    dcol: &mut [T],
    g: &ConvGeom,
    segs: &[Seg],
    width: usize,
    dx: &mut [T],
) {
    let kk = g.kk();
    if g.same_size() {
        dcol[..g.kdim() * width]
            .par_chunks_mut(width)
            .enumerate()
            .for_each(|(r, row)| {
                let (kz, ky, kx) = kernel_offsets(g, r % kk);
                for seg in segs {
                    let part = &mut row[seg.off..seg.off + seg.cols];
                    zero_padding(g, seg.p0, [kz, ky, kx], part);
                }
            });
    }
    let dcol = &*dcol;
    let seg_runs: Vec<Vec<Run>> = segs.iter().map(|s| runs(g, s.p0, s.cols)).collect();
    let sx = g.stride[2];
    let (b0, b1) = (segs[0].b, segs[segs.len() - 1].b + 1);
    dx[b0 * g.cin * g.p_in()..b1 * g.cin * g.p_in()]
        .par_chunks_mut(g.p_in())
        .enumerate()
        .for_each(|(q, dxc)| {
            let (b, c) = (b0 + q / g.cin, q % g.cin);
            for (seg, rs) in segs.iter().zip(&seg_runs).filter(|(s, _)| s.b == b) {
                for rem in 0..kk {
                    let r = c * kk + rem;
                    let row = &dcol[r * width + seg.off..r * width + seg.off + seg.cols];
                    let (kz, ky, kx) = kernel_offsets(g, rem);
                    if g.same_size() {
                        let (c0, i0, i1) = same_size_span(g, seg.p0, seg.cols, [kz, ky, kx]);
                        add_into(&mut dxc[c0..c0 + (i1 - i0)], &row[i0..i1]);
                        continue;
                    }
                    for run in rs {
                        if let Some((base, ix0, lo, hi)) = run_span(g, run, kz, ky, kx) {
                            let start = (base as isize + ix0 + (lo * sx) as isize) as usize;
                            let part = &row[run.j + lo..run.j + hi];
                            if sx == 1 {
                                add_into(&mut dxc[start..start + part.len()], part);
                            } else {
                                for (k, &v) in part.iter().enumerate() {
                                    dxc[start + k * sx] += v;
                                }
                            }
                        }
                    }
                }
            }
        });
}

/// `dst += src`, element by element.
fn add_into<T: Float>(dst: &mut [T], src: &[T]) {
    dst.iter_mut().zip(src).for_each(|(d, &v)| *d += v);
}

/// Copies the segments' columns of `t` ((n × rows × p), e.g. y or dy) into `buf` (rows × width), or back.
pub(super) fn gather_segments<T: Float>(
    t: &[T],
    rows: usize,
    p: usize,
    segs: &[Seg],
    width: usize,
    buf: &mut [T],
) {
    buf[..rows * width]
        .par_chunks_mut(width)
        .enumerate()
        .for_each(|(r, row)| {
            for s in segs {
                let src = (s.b * rows + r) * p + s.p0;
                row[s.off..s.off + s.cols].copy_from_slice(&t[src..src + s.cols]);
            }
        });
}

/// The inverse of [`gather_segments`]: writes `buf`'s columns back into `t`.
pub(super) fn scatter_segments<T: Float>(
    buf: &[T],
    rows: usize,
    p: usize,
    segs: &[Seg],
    width: usize,
    t: &mut [T],
) {
    for s in segs {
        let item = &mut t[s.b * rows * p..(s.b + 1) * rows * p];
        item.par_chunks_mut(p).enumerate().for_each(|(r, out)| {
            out[s.p0..s.p0 + s.cols]
                .copy_from_slice(&buf[r * width + s.off..r * width + s.off + s.cols]);
        });
    }
}

/// [`scatter_segments`] for a chunk whose columns are in tap order: column j of `buf` (rows × width) goes to
/// its segment's item at its output position. The chunk's items are consecutive ([`chunks`]), so their planes
/// (item, row) of `t` are written in one parallel pass.
pub(super) fn scatter_columns<T: Float>(
    buf: &[T],
    rows: usize,
    p: usize,
    segs: &[Seg],
    order: &TapOrder,
    width: usize,
    t: &mut [T],
) {
    // per segment, its (chunk column, output position) pairs
    let mut cols = vec![Vec::new(); segs.len()];
    for (j, &(s, q)) in order.cols.iter().enumerate() {
        cols[s as usize].push((j, q as usize));
    }
    let b0 = segs[0].b;
    assert!(
        segs.iter().enumerate().all(|(i, s)| s.b == b0 + i),
        "scatter_columns: a chunk's items are consecutive"
    );
    t[b0 * rows * p..(b0 + segs.len()) * rows * p]
        .par_chunks_mut(p)
        .enumerate()
        .for_each(|(plane, out)| {
            let src = &buf[(plane % rows) * width..][..width];
            for &(j, q) in &cols[plane / rows] {
                out[q] = src[j];
            }
        });
}

/// `C (+)= A · col` (or `A · colᵀ` when `transposed`) for the chunk's im2col matrix `col` of `x` (its columns
/// in `order` if given), `epi` (bias, ReLU) applied in the store. For f32 on the packed kernel the im2col rows
/// go straight into the GEMM's B panels; otherwise `col` is stored in `buf` first. Both give the same bits.
#[allow(clippy::too_many_arguments)]
pub(super) fn mul_im2col<T: Float>(
    lhs: &Lhs<T>,
    x: &[T],
    g: &ConvGeom,
    segs: &[Seg],
    width: usize,
    transposed: bool,
    buf: &mut Vec<T>,
    c: &mut [T],
    ldc: usize,
    acc: bool,
    epi: RowEpilogue<T>,
    order: Option<&TapOrder>,
    phased: Option<&Phased>,
) {
    let par = gemm_par();
    let n = if transposed { g.kdim() } else { width };
    if let (true, Some(x32)) = (lhs.is_packed(), as_f32(x)) {
        let src = Im2col::new(x32, g, segs, order, phased);
        let rhs = if transposed {
            Rhs::RowsTransposed(&src)
        } else {
            Rhs::Rows(&src)
        };
        lhs.mul_generated(n, rhs, c, ldc, acc, epi, par);
    } else {
        buf.resize(g.kdim() * width, T::zero());
        Im2col::new(x, g, segs, order, phased).store(width, buf);
        let rhs = if transposed {
            Operand::transposed(buf, width)
        } else {
            Operand::rows(buf, width)
        };
        lhs.mul(n, rhs, c, ldc, acc, epi, par);
    }
}
