//! A strided conv's input split into its stride's phases (each phase a dense map, read by the direct and
//! broadcast paths and by strided im2col rows), and the zero-padded grid a direct conv computes over.

use super::geom::{ConvGeom, kernel_offsets};
use crate::kernels::alloc::par_filled;
use crate::kernels::gemm::{as_f32, as_f32_mut};
use crate::tensor::Float;
use rayon::prelude::*;

/// `out[k] = src[first + k·sx]` (an im2col row of a strided conv, or one phase of an input row): for stride 2 in
/// f32 on AVX2, 8 outputs from each 16 floats of src by one shuffle and one lane permute ([`deinterleave_avx2`],
/// the even or the odd lanes of the 16 from `first` rounded down to even); the rest one by one.
pub(super) fn copy_strided<T: Float>(src: &[T], first: usize, sx: usize, out: &mut [T]) {
    let (odd, start) = (first % 2 == 1, first - first % 2);
    let blocks = if sx == 2 {
        (out.len() / 8).min((src.len() - start) / 16)
    } else {
        0
    };
    let mut done = 0;
    #[cfg(target_arch = "x86_64")]
    if blocks > 0
        && std::arch::is_x86_feature_detected!("avx2")
        && let (Some(s), Some(o)) = (
            as_f32(&src[start..start + 16 * blocks]),
            as_f32_mut(&mut out[..8 * blocks]),
        )
    {
        // SAFETY: the CPU has AVX2 (checked above); s holds 16 floats per 8 of o.
        unsafe { deinterleave_avx2(s, o, odd) };
        done = 8 * blocks;
    }
    for (k, v) in out.iter_mut().enumerate().skip(done) {
        *v = src[first + k * sx];
    }
}

/// `o[k] = s[2k]` (or `s[2k + 1]` when `odd`) for whole blocks of 8 outputs.
///
/// # Safety
/// The CPU supports AVX2, and `s.len() == 2 * o.len()`, a multiple of 16.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn deinterleave_avx2(s: &[f32], o: &mut [f32], odd: bool) {
    use std::arch::x86_64::*;
    assert!(s.len() == 2 * o.len() && o.len().is_multiple_of(8));
    for (o, s) in o.chunks_exact_mut(8).zip(s.chunks_exact(16)) {
        // SAFETY: each load reads 8 of s's 16 floats and the store writes o's 8.
        unsafe {
            let (a, b) = (
                _mm256_loadu_ps(s.as_ptr()),
                _mm256_loadu_ps(s.as_ptr().add(8)),
            );
            // (a0 a2 b0 b2 | a4 a6 b4 b6) (or a1 a3 b1 b3 | ...), then the 64-bit pairs reordered to
            // (a0 a2 a4 a6 b0 b2 b4 b6)
            let lanes = if odd {
                _mm256_shuffle_ps::<0xdd>(a, b)
            } else {
                _mm256_shuffle_ps::<0x88>(a, b)
            };
            let v = _mm256_castpd_ps(_mm256_permute4x64_pd::<0xd8>(_mm256_castps_pd(lanes)));
            _mm256_storeu_ps(o.as_mut_ptr(), v);
        }
    }
}

/// The zero-padded input of a direct conv split into its stride's phases: per axis, padded position i (of
/// Dp = D + 2·pad) goes to phase i % s at index i / s, so an item's channel holds `sz·sy·sx` phase volumes of
/// Dq x Hq x Wq (Dq = ceil(Dp / sz), ...), phase (qz, qy, qx) at (qz·sy + qy)·sx + qx. With stride 1 there is
/// one phase, the padded input itself.
pub(super) struct Phases {
    /// (n, cin, phases, Dq, Hq, Wq), then `slack` zeros.
    pub(super) data: Vec<f32>,
    /// Dq, Hq, Wq.
    pub(super) dims: [usize; 3],
    /// The stride (phases per axis).
    pub(super) stride: [usize; 3],
    /// Floats per channel (all its phases).
    pub(super) channel: usize,
}

impl Phases {
    /// The phases of `x` for `g`, with `slack` zeros after the last item (the reads of a direct conv's last
    /// tiles past its last run).
    pub(super) fn new(x: &[f32], g: &ConvGeom, slack: usize) -> Self {
        Self::shape(g).filled(x, g, slack)
    }

    /// The layout alone (no data yet): enough for [`Phases::windows`] and [`Phases::offset`].
    pub(super) fn shape(g: &ConvGeom) -> Self {
        let dims = [0, 1, 2].map(|i| (g.ins[i] + 2 * g.pad[i]).div_ceil(g.stride[i]));
        let channel = dims.iter().chain(&g.stride).product::<usize>();
        Phases {
            data: Vec::new(),
            dims,
            stride: g.stride,
            channel,
        }
    }

    /// Writes x into the layout of [`Phases::shape`], the padding and `slack` zeros after it.
    pub(super) fn filled(mut self, x: &[f32], g: &ConvGeom, slack: usize) -> Self {
        let channel = self.channel;
        let ([d, h, w], [pd, ph, pw], [sz, sy, sx]) = (g.ins, g.pad, g.stride);
        let (planes, vol) = (g.n * g.cin, self.dims.iter().product::<usize>());
        let [_, hq, wq] = self.dims;
        // where each input plane z and row y land: the phase's offset (in volumes) and the index inside it
        // (`offset` split by axis and hoisted: its divisions once per plane and row, not per row and phase)
        let at = |n: usize, pad: usize, s: usize| -> Vec<(usize, usize)> {
            (0..n).map(|i| ((i + pad) % s, (i + pad) / s)).collect()
        };
        let (zs, ys) = (at(d, pd, sz), at(h, ph, sy));
        // x-phase q of a row holds padded x = q, q + s, ... at indices 0, 1, ...: those inside the row, from
        // index t0 on, are row[first], row[first + s], ...: (offset of the first, first, count) per phase
        let xs: Vec<(usize, usize, usize)> = (0..sx)
            .filter_map(|q| {
                let t0 = pw.saturating_sub(q).div_ceil(sx);
                let first = q + t0 * sx - pw;
                (first < w).then(|| (q * vol + t0, first, (w - first).div_ceil(sx)))
            })
            .collect();
        // each channel's phases zeroed (the padding) and filled by one task; then the slack's zeros
        let data = par_filled(planes * channel + slack, channel, |i, dst: &mut [f32]| {
            if i >= planes {
                return;
            }
            let src = &x[i * g.p_in()..(i + 1) * g.p_in()];
            for (plane, &(qz, jz)) in src.chunks_exact(h * w).zip(&zs) {
                for (row, &(qy, jy)) in plane.chunks_exact(w).zip(&ys) {
                    let base = (qz * sy + qy) * sx * vol + (jz * hq + jy) * wq;
                    if sx == 1 {
                        // a row of one phase: contiguous
                        dst[base + pw..base + pw + w].copy_from_slice(row);
                    } else {
                        for &(o, first, count) in &xs {
                            copy_strided(row, first, sx, &mut dst[base + o..base + o + count]);
                        }
                    }
                }
            }
        });
        self.data = data;
        self
    }

    /// Offset of padded position i inside its channel: phase i % s at index i / s.
    pub(super) fn offset(&self, i: [usize; 3]) -> usize {
        let ([_, hq, wq], s) = (self.dims, self.stride);
        let vol = self.dims.iter().product::<usize>();
        let phase = (i[0] % s[0] * s[1] + i[1] % s[1]) * s[2] + i[2] % s[2];
        phase * vol + ((i[0] / s[0]) * hq + i[1] / s[1]) * wq + i[2] / s[2]
    }

    /// Where each im2col row starts for output position 0 ([`Phases::row_offset`]), and where each run of
    /// `rows_per_run` output rows starts past that: the run holding output row (oz, oy) (oy a multiple of
    /// `rows_per_run`, which is 1 or Ho) at `(oz·Hq + oy)·Wq`. Row r at output (oz, oy, ox) is then `rows[r] +
    /// starts[run] + (oy % rows_per_run)·Wq + ox` (a [`Shifted`]'s offsets).
    pub(super) fn windows(&self, g: &ConvGeom, rows_per_run: usize) -> (Vec<usize>, Vec<usize>) {
        let ([od, oh, _], [_, hq, wq]) = (g.outs, self.dims);
        let rows = (0..g.kdim())
            .map(|r| {
                let (kz, ky, kx) = kernel_offsets(g, r % g.kk());
                self.row_offset(r / g.kk(), [kz, ky, kx])
            })
            .collect();
        let starts = (0..od * oh)
            .step_by(rows_per_run)
            .map(|r| ((r / oh) * hq + r % oh) * wq)
            .collect();
        (rows, starts)
    }

    /// Where im2col row (c, kz, ky, kx) starts for output position 0: padded position k of channel c.
    pub(super) fn row_offset(&self, c: usize, k: [usize; 3]) -> usize {
        c * self.channel + self.offset(k)
    }
}

/// Where a direct conv puts its output columns (docs/architecture.md "The packed GEMM", direct convolutions).
/// The GEMM's B is read in runs of whole vectors (NR/2 floats, see [`Shifted`]), so unless Wo is a multiple of a
/// vector some columns are computed and dropped. Two layouts, whichever computes fewer columns:
/// - a run per output row, Wo rounded up to a vector (`pitch` = `run`);
/// - a run per output plane: Ho rows of the phase's padded width Wq (`pitch` = Wq), the run rounded up to a
///   vector. Column `oy·Wq + ox` of a run reads the same input as output (oy, ox) would, so the kept columns
///   (ox < Wo) are the conv's outputs, and the dropped ones read the padding and the next row (at 40x40 with
///   a 3x3 kernel, 2 columns in 42; at 20x20, 48 in 448).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) struct DirectGrid {
    /// Columns from one output row to the next inside a run.
    pub(super) pitch: usize,
    /// Columns per run: a whole number of vectors.
    pub(super) run: usize,
    /// Output rows per run: 1 or Ho.
    pub(super) rows_per_run: usize,
}

impl DirectGrid {
    /// The layout of the two that computes fewer columns for vectors of `nr / 2` floats.
    pub(super) fn new(g: &ConvGeom, nr: usize) -> Self {
        let lanes = nr / 2;
        let [_, oh, wo] = g.outs;
        let wq = Phases::shape(g).dims[2];
        let row = DirectGrid {
            pitch: wo.next_multiple_of(lanes),
            run: wo.next_multiple_of(lanes),
            rows_per_run: 1,
        };
        let plane = DirectGrid {
            pitch: wq,
            run: (oh * wq).next_multiple_of(lanes),
            rows_per_run: oh,
        };
        if plane.columns(g) < row.columns(g) {
            plane
        } else {
            row
        }
    }

    /// Columns computed per item.
    pub(super) fn columns(&self, g: &ConvGeom) -> usize {
        g.outs[0] * g.outs[1] / self.rows_per_run * self.run
    }

    /// Every computed column is an output: the product writes the output itself.
    pub(super) fn exact(&self, g: &ConvGeom) -> bool {
        self.columns(g) == g.p_out()
    }

    /// Copies one item's kept columns from `wide` (rows of [`DirectGrid::columns`]) to `y` (rows of P_out).
    pub(super) fn compact<T: Float>(&self, g: &ConvGeom, wide: &[T], y: &mut [T]) {
        let (wo, cols) = (g.outs[2], self.columns(g));
        y.par_chunks_mut(g.p_out())
            .zip(wide.par_chunks(cols))
            .for_each(|(yc, wc)| {
                for (r, out_row) in yc.chunks_exact_mut(wo).enumerate() {
                    let (run, row) = (r / self.rows_per_run, r % self.rows_per_run);
                    let o = run * self.run + row * self.pitch;
                    out_row.copy_from_slice(&wc[o..o + wo]);
                }
            });
    }
}
