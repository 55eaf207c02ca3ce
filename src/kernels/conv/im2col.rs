//! Implicit im2col: the rows of the im2col matrix written straight into the GEMM's B panels (`RowSource`),
//! from the input, or from its stride phases for a strided conv, with gathers for small maps.

use super::chunks::{Run, Seg, run_span, runs};
use super::geom::{ConvGeom, kernel_offsets, same_size_span};
use super::phases::{Phases, copy_strided};
use crate::kernels::gemm::{Kernel, RowSource};
use crate::kernels::gemm::{as_f32, as_f32_mut};
use crate::tensor::Float;
use rayon::prelude::*;

/// The im2col matrix of one chunk (kdim × width) over `x` (n × cin × p_in): row r is input channel and kernel
/// offset (c, kz, ky, kx), column j an output position of one of the chunk's segments. Its rows are produced
/// on demand, whole (the stored im2col of f64 and the faer fallback) or in pieces straight into the packed
/// GEMM's B panels (f32: no kdim × width buffer is written and read back).
pub(super) struct Im2col<'a, T> {
    pub(super) x: &'a [T],
    pub(super) g: &'a ConvGeom,
    pub(super) segs: &'a [Seg],
    /// Each segment's runs along output rows, in increasing column order.
    pub(super) runs: Vec<Vec<Run>>,
    /// For a chunk of whole small items ([`GATHER_MAX_POSITIONS`]): per kernel offset and chunk column, the
    /// element of x read for input channel 0 (channel c reads c·p_in further on), or `u32::MAX` for the
    /// padding (`kk × width`). Each row is then one indexed copy instead of runs and padding passes of a few
    /// floats each.
    pub(super) gather: Option<Vec<u32>>,
    /// The chunk's width (its columns).
    pub(super) width: usize,
    /// The chunk's columns in tap order ([`TapOrder`]), or None: in segment order.
    pub(super) order: Option<&'a TapOrder>,
    /// For a strided conv in f32 that is not gathered: its input split into phases, from which each output
    /// row of an im2col row is one contiguous copy ([`Phased`]).
    pub(super) phased: Option<&'a Phased>,
}

/// A strided conv's zero-padded input split into its stride's phases ([`Phases`]), for the items of one
/// chunk, with the offsets of [`Phases::windows`] for runs of one output row: im2col row r at output (oz, oy,
/// ox) of item b is `data[(b - items.start)·cin·channel + rows[r] + starts[oz·Ho + oy] + ox]`. Each output row
/// of an im2col row is then one contiguous copy, with no padding to clear and no stride to follow (the strided
/// rows were made a run of Wo at a time, element by element or by shuffles, and took half of a stride-2 3D
/// conv's forward). Only a chunk's items are split at a time, so the copy stays within the im2col budget's
/// order of size rather than that of the whole input.
pub(super) struct Phased {
    pub(super) xq: Phases,
    pub(super) rows: Vec<usize>,
    pub(super) starts: Vec<usize>,
    pub(super) items: std::ops::Range<usize>,
}

/// The [`Phased`] input of the chunk being computed, made anew when a chunk reaches other items.
pub(super) struct PhasedChunks<'x> {
    /// x in f32, for a strided conv with a kernel of more than one tap (None: rows made from x itself).
    pub(super) x: Option<&'x [f32]>,
    pub(super) cur: Option<Phased>,
}

impl<'x> PhasedChunks<'x> {
    /// For conv `g` over `x`: phases only in f32, at a stride, and for a kernel of more than one tap (the
    /// convs whose windows do not overlap are pointwise convs of their patches instead).
    pub(super) fn new<T: Float>(x: &'x [T], g: &ConvGeom) -> Self {
        let strided = g.stride != [1, 1, 1] && g.kk() > 1;
        PhasedChunks {
            x: as_f32(x).filter(|_| strided),
            cur: None,
        }
    }

    /// The phases of chunk `segs`'s items, or None when the chunk is gathered (its taps skipped) or the conv
    /// takes no phases.
    pub(super) fn get(&mut self, g: &ConvGeom, segs: &[Seg]) -> Option<&Phased> {
        let x = self.x?;
        if gathered(g, segs, x.len()) {
            return None;
        }
        let items = segs.first()?.b..segs.last()?.b + 1;
        if self.cur.as_ref().is_none_or(|p| p.items != items) {
            self.cur = None;
            let per = g.cin * g.p_in();
            let sub = ConvGeom {
                n: items.len(),
                ..*g
            };
            let xq = Phases::new(&x[items.start * per..items.end * per], &sub, 0);
            let (rows, starts) = xq.windows(g, 1);
            self.cur = Some(Phased {
                xq,
                rows,
                starts,
                items,
            });
        }
        self.cur.as_ref()
    }
}

impl Phased {
    /// Row r over output positions q0..q0 + dst.len() of item b.
    pub(super) fn fill(&self, g: &ConvGeom, b: usize, r: usize, q0: usize, dst: &mut [f32]) {
        let wo = g.outs[2];
        let base = (b - self.items.start) * g.cin * self.xq.channel + self.rows[r];
        let mut o = 0;
        while o < dst.len() {
            let q = q0 + o;
            let (row, ox) = (q / wo, q % wo);
            let len = (wo - ox).min(dst.len() - o);
            let src = base + self.starts[row] + ox;
            dst[o..o + len].copy_from_slice(&self.xq.data[src..src + len]);
            o += len;
        }
    }
}

/// The columns of a chunk of whole small items sorted by the kernel offsets that read inside the input, so
/// that a GEMM tile of neighbouring columns shares its padding taps and skips them ([`RowSource::live_rows`]):
/// at the 4 x 5 views of ResNet-18's layer4, 28% of a 3x3 conv's taps read padding, and a tile of unsorted
/// columns (spanning whole views) has none to skip (docs/architecture.md "The packed GEMM", padding taps
/// skipped).
pub(super) struct TapOrder {
    /// The conv's [`gather_table`], from which the order was made (the chunk's gather index is built from it).
    pub(super) table: Vec<u32>,
    /// Per column: its segment and the output position it holds.
    pub(super) cols: Vec<(u32, u32)>,
    /// Per column: bit r set when kernel offset r reads inside the input.
    pub(super) taps: Vec<u64>,
}

/// The tap order of a chunk over an input of `len` elements, or None when the chunk is not gathered
/// ([`gathered`]), has more than 64 kernel offsets, or reads no padding. Columns sort by tap count (most
/// first), then tap set, segment and position: a fixed order that depends only on the geometry.
pub(super) fn tap_order(g: &ConvGeom, segs: &[Seg], len: usize) -> Option<TapOrder> {
    let (p, kk) = (g.p_out(), g.kk());
    if !gathered(g, segs, len) || kk > 64 {
        return None;
    }
    let table = gather_table(g);
    let taps: Vec<u64> = (0..p)
        .map(|q| {
            (0..kk)
                .filter(|&r| table[r * p + q] != u32::MAX)
                .fold(0, |m, r| m | 1 << r)
        })
        .collect();
    if taps.iter().all(|&t| t == all_taps(kk)) {
        return None;
    }
    let mut cols: Vec<(u32, u32)> = (0..segs.len() as u32)
        .flat_map(|s| (0..p as u32).map(move |q| (s, q)))
        .collect();
    cols.sort_by_key(|&(s, q)| {
        let t = taps[q as usize];
        (std::cmp::Reverse(t.count_ones()), t, s, q)
    });
    let taps = cols.iter().map(|&(_, q)| taps[q as usize]).collect();
    Some(TapOrder { table, cols, taps })
}

/// The mask of all `kk` (≤ 64) kernel offsets.
fn all_taps(kk: usize) -> u64 {
    if kk == 64 { u64::MAX } else { (1 << kk) - 1 }
}

/// Whether a chunk over an input of `len` elements is filled through a gather table: several whole items of
/// at most [`GATHER_MAX_POSITIONS`] output positions, and the table's offsets (into all of x) fit a u32.
pub(super) fn gathered(g: &ConvGeom, segs: &[Seg], len: usize) -> bool {
    let p = g.p_out();
    segs.len() > 1
        && p <= GATHER_MAX_POSITIONS
        && segs.iter().all(|s| s.p0 == 0 && s.cols == p)
        && len < u32::MAX as usize
}

/// Items with at most this many output positions (a ResNet's layer3 and layer4 views) are filled through a
/// gather table when a chunk holds several of them side by side.
const GATHER_MAX_POSITIONS: usize = 128;

/// The gather table of [`Im2col`]: `kk × p_out` input positions (`u32::MAX` where the kernel reads padding).
fn gather_table(g: &ConvGeom) -> Vec<u32> {
    let [od, oh, ow] = g.outs;
    let [d, h, w] = g.ins;
    let at = |o: usize, k: usize, axis: usize, n: usize| {
        (o * g.stride[axis] + k)
            .checked_sub(g.pad[axis])
            .filter(|&i| i < n)
    };
    let mut t = Vec::with_capacity(g.kk() * g.p_out());
    for rem in 0..g.kk() {
        let (kz, ky, kx) = kernel_offsets(g, rem);
        for oz in 0..od {
            for oy in 0..oh {
                for ox in 0..ow {
                    let i = match (at(oz, kz, 0, d), at(oy, ky, 1, h), at(ox, kx, 2, w)) {
                        (Some(iz), Some(iy), Some(ix)) => ((iz * h + iy) * w + ix) as u32,
                        _ => u32::MAX,
                    };
                    t.push(i);
                }
            }
        }
    }
    t
}

/// Along axis i of size n, the output indices [max(-o, 0), min(n - o, n)) read inside the input, o = k - pad.
fn valid_range(g: &ConvGeom, i: usize, n: usize, k: usize) -> (usize, usize) {
    let (n, o) = (n as isize, k as isize - g.pad[i] as isize);
    ((-o).clamp(0, n) as usize, (n - o).clamp(0, n) as usize)
}

/// Zeroes the entries of `dst` (output positions `q0..`) whose input position for kernel offset `k` lies in
/// the padding, for a conv as in [`same_size_span`]: whole planes and the first or last rows of each plane by
/// fills, the first or last columns of every row by one strided pass per column (a pad's width, usually one).
pub(super) fn zero_padding<T: Float>(g: &ConvGeom, q0: usize, k: [usize; 3], dst: &mut [T]) {
    let [d, h, w] = g.ins;
    let q1 = q0 + dst.len();
    if q1 == q0 {
        return;
    }
    let mut zero = |lo: usize, hi: usize| {
        let (lo, hi) = (lo.max(q0), hi.min(q1));
        if lo < hi {
            dst[lo - q0..hi - q0].fill(T::zero());
        }
    };
    let ((z0, z1), (y0, y1)) = (valid_range(g, 0, d, k[0]), valid_range(g, 1, h, k[1]));
    let plane = h * w;
    zero(0, z0 * plane);
    zero(z1 * plane, d * plane);
    if y0 > 0 || y1 < h {
        for p in (q0 / plane..=(q1 - 1) / plane).map(|oz| oz * plane) {
            zero(p, p + y0 * w);
            zero(p + y1 * w, p + plane);
        }
    }
    let (x0, x1) = valid_range(g, 2, w, k[2]);
    for col in (0..x0).chain(x1..w) {
        // the first entry of dst in output column `col`
        let first = (col + w - q0 % w) % w;
        dst.iter_mut()
            .skip(first)
            .step_by(w)
            .for_each(|v| *v = T::zero());
    }
}

impl<'a, T: Float> Im2col<'a, T> {
    /// The chunk `segs` of x's im2col matrix, its columns in segment order or, given one, in `order` (which
    /// must be `tap_order(g, segs, x.len())`).
    pub(super) fn new(
        x: &'a [T],
        g: &'a ConvGeom,
        segs: &'a [Seg],
        order: Option<&'a TapOrder>,
        phased: Option<&'a Phased>,
    ) -> Self {
        let (p, pin) = (g.p_out(), g.p_in());
        let width = segs.iter().map(|s| s.off + s.cols).max().unwrap_or(0);
        // the chunk's columns as (segment, output position)
        let cols = |j: usize| match order {
            Some(o) => (o.cols[j].0 as usize, o.cols[j].1 as usize),
            None => (j / p, j % p),
        };
        // offsets from channel 0 of x
        let gather = gathered(g, segs, x.len()).then(|| {
            // the tap order's table, or the same one made here
            let own;
            let table = match order {
                Some(o) => &o.table,
                None => {
                    own = gather_table(g);
                    &own
                }
            };
            let mut t = Vec::with_capacity(g.kk() * width);
            for rem in 0..g.kk() {
                t.extend((0..width).map(|j| {
                    let (s, q) = cols(j);
                    match table[rem * p + q] {
                        u32::MAX => u32::MAX,
                        i => (segs[s].b * g.cin * pin) as u32 + i,
                    }
                }));
            }
            t
        });
        debug_assert!(
            order.is_none() || gather.is_some(),
            "a tap order needs a gathered chunk"
        );
        // phases only without a gather table (a chunk of small items is gathered, its taps skipped:
        // PhasedChunks::get gives it none), and runs only without either
        debug_assert!(
            phased.is_none() || gather.is_none(),
            "a gathered chunk takes no phases"
        );
        let runs = match (&gather, phased) {
            (None, None) => segs.iter().map(|s| runs(g, s.p0, s.cols)).collect(),
            _ => Vec::new(),
        };
        Im2col {
            x,
            g,
            segs,
            runs,
            gather,
            width,
            order,
            phased,
        }
    }

    /// Writes columns `cols` of row `r` into `dst` (zero where the kernel reaches into the padding).
    pub(super) fn fill_row(&self, r: usize, cols: std::ops::Range<usize>, dst: &mut [T]) {
        let g = self.g;
        let (kk, pin, sx) = (g.kk(), g.p_in(), g.stride[2]);
        let (c, rem) = (r / kk, r % kk);
        let (kz, ky, kx) = kernel_offsets(g, rem);
        if let Some(t) = &self.gather {
            let (xc, w) = (&self.x[c * pin..], self.width);
            let idx = &t[rem * w + cols.start..rem * w + cols.end];
            if !gather_avx512(xc, idx, dst) {
                for (v, &i) in dst.iter_mut().zip(idx) {
                    // u32::MAX is past every channel: the padding reads as zero
                    *v = xc.get(i as usize).copied().unwrap_or(T::zero());
                }
            }
            return;
        }
        for (si, seg) in self.segs.iter().enumerate() {
            // the part of cols in this segment, in the segment's own columns
            let (a, b) = (
                cols.start.max(seg.off) - seg.off,
                cols.end.min(seg.off + seg.cols).saturating_sub(seg.off),
            );
            if a >= b {
                continue;
            }
            let dst = &mut dst[seg.off + a - cols.start..seg.off + b - cols.start];
            if let (Some(ph), Some(d)) = (self.phased, as_f32_mut(dst)) {
                ph.fill(g, seg.b, r, seg.p0 + a, d);
                continue;
            }
            let xc = &self.x[(seg.b * g.cin + c) * pin..(seg.b * g.cin + c + 1) * pin];
            if g.same_size() {
                // one contiguous copy, then the padding cleared
                let (c0, i0, i1) = same_size_span(g, seg.p0 + a, dst.len(), [kz, ky, kx]);
                dst[..i0].fill(T::zero());
                dst[i0..i1].copy_from_slice(&xc[c0..c0 + (i1 - i0)]);
                dst[i1..].fill(T::zero());
                zero_padding(g, seg.p0 + a, [kz, ky, kx], dst);
                continue;
            }
            let rs = &self.runs[si];
            let first = rs.partition_point(|run| run.j + run.run <= a);
            for run in rs[first..].iter().take_while(|run| run.j < b) {
                // positions t in [ta, tb) of the run fall in cols
                let (ta, tb) = (a.max(run.j) - run.j, b.min(run.j + run.run) - run.j);
                let out = &mut dst[run.j + ta - a..run.j + tb - a];
                match run_span(g, run, kz, ky, kx) {
                    None => out.fill(T::zero()),
                    Some((base, ix0, lo, hi)) => {
                        let (lo, hi) = (lo.clamp(ta, tb), hi.clamp(ta, tb));
                        out[..lo - ta].fill(T::zero());
                        out[hi - ta..].fill(T::zero());
                        let start = (base as isize + ix0 + (lo * sx) as isize) as usize;
                        let out = &mut out[lo - ta..hi - ta];
                        if sx == 1 {
                            out.copy_from_slice(&xc[start..start + (hi - lo)]);
                        } else if !out.is_empty() {
                            copy_strided(xc, start, sx, out);
                        }
                    }
                }
            }
        }
    }

    /// Stores the whole matrix in `col` (kdim × width, row-major).
    pub(super) fn store(&self, width: usize, col: &mut [T]) {
        col[..self.g.kdim() * width]
            .par_chunks_mut(width)
            .enumerate()
            .for_each(|(r, row)| self.fill_row(r, 0..width, row));
    }
}

impl RowSource for Im2col<'_, f32> {
    fn row(&self, r: usize, cols: std::ops::Range<usize>, dst: &mut [f32]) {
        self.fill_row(r, cols, dst)
    }

    /// In tap order, row (c, r) is zero in every column whose taps lack r: the rows whose kernel offset no
    /// column of `cols` reads inside the input are left out.
    fn live_rows(
        &self,
        cols: std::ops::Range<usize>,
        rows: std::ops::Range<usize>,
        live: &mut Vec<u32>,
    ) -> bool {
        let Some(o) = self.order else {
            return false;
        };
        let kk = self.g.kk();
        let taps = o.taps[cols].iter().fold(0, |m, &t| m | t);
        if taps == all_taps(kk) {
            return false;
        }
        live.clear();
        live.extend(
            rows.enumerate()
                .filter(|&(_, r)| taps >> (r % kk) & 1 == 1)
                .map(|(i, _)| i as u32),
        );
        true
    }
}

/// `dst[j] = xc[idx[j]]`, or zero where `idx[j]` is past `xc` (the padding), by AVX-512 masked gathers of 16
/// lanes, when T is f32 and the AVX-512 kernel is in use; false (nothing written) otherwise. Same values as
/// the scalar loop of [`Im2col::fill_row`]. Only on the AVX-512 kernel: gathers on AVX2-only CPUs are slower
/// than scalar loads (docs/architecture.md "The packed GEMM", convolutions).
fn gather_avx512<T: Float>(xc: &[T], idx: &[u32], dst: &mut [T]) -> bool {
    #[cfg(target_arch = "x86_64")]
    if Kernel::detected() == Some(Kernel::Avx512)
        && let (Some(x), Some(d)) = (as_f32(xc), as_f32_mut(dst))
        && x.len() <= i32::MAX as usize
    {
        // SAFETY: the AVX-512 kernel is only detected on a CPU with AVX-512F; the lengths agree (asserted
        // inside), and every lane the gather reads has an index below x.len() ≤ i32::MAX (the mask).
        unsafe { gather_avx512_f32(x, idx, d) };
        return true;
    }
    let _ = (xc, idx, dst);
    false
}

/// [`gather_avx512`]'s kernel.
///
/// # Safety
/// The CPU supports AVX-512F, and `x.len() <= i32::MAX`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn gather_avx512_f32(x: &[f32], idx: &[u32], dst: &mut [f32]) {
    use std::arch::x86_64::*;
    assert_eq!(
        idx.len(),
        dst.len(),
        "gather: index and destination lengths"
    );
    let len = _mm512_set1_epi32(x.len() as i32);
    for j in (0..dst.len()).step_by(16) {
        let lanes = (dst.len() - j).min(16);
        let tail: __mmask16 = if lanes == 16 { !0 } else { (1u16 << lanes) - 1 };
        // SAFETY: the masked load and store touch only lanes < `lanes`, inside idx and dst from j; the gather
        // reads x[i] only in lanes whose index i (unsigned) is below x.len(), and x.len() fits an i32, so the
        // signed 32-bit offsets the instruction uses are the same i.
        unsafe {
            let i = _mm512_maskz_loadu_epi32(tail, idx.as_ptr().add(j) as *const i32);
            let inside = tail & _mm512_cmplt_epu32_mask(i, len);
            let v = _mm512_mask_i32gather_ps::<4>(_mm512_setzero_ps(), inside, i, x.as_ptr());
            _mm512_mask_storeu_ps(dst.as_mut_ptr().add(j), tail, v);
        }
    }
}
