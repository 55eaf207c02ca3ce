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

use rayon::prelude::*;

use crate::kernels::alloc::{par_filled, par_zeroed};
use crate::kernels::gemm::{
    Lhs, Operand, RowEpilogue, as_f32, as_f32_mut, from_f32_vec, gemm_par, gemm_strided,
};
use crate::kernels::packed::{
    ChannelPanels, Kernel, PackedA, Rhs, RowSource, Shifted, broadcast_conv,
};
use crate::tensor::Float;

/// Upper bound on one im2col (or col2im) tile buffer, in bytes. Kept below glibc's largest mmap threshold
/// (32 MB) so the buffers are recycled by the allocator instead of being mapped and page-faulted anew on every
/// call (measured: first-touch faults on 64 MB tiles cost as much as the im2col itself).
pub const IM2COL_BUDGET_BYTES: usize = 16 << 20;

thread_local! {
    static BUDGET_OVERRIDE: std::cell::Cell<Option<usize>> = const { std::cell::Cell::new(None) };
}

/// Overrides the im2col tile budget for convolutions called from this thread (tests use it to force many
/// tiles on small inputs); `None` restores [`IM2COL_BUDGET_BYTES`].
pub fn set_thread_im2col_budget(bytes: Option<usize>) {
    BUDGET_OVERRIDE.with(|b| b.set(bytes));
}

thread_local! {
    static DIRECT_OVERRIDE: std::cell::Cell<Option<bool>> = const { std::cell::Cell::new(None) };
}

/// Forces (`Some(true)`) or forbids (`Some(false)`) direct convolutions (`conv_direct`) for every conv
/// called from this thread that could run direct; `None` restores the rule of `direct_applies`. Tests
/// use it to compare the direct and im2col paths at any shape.
pub fn set_thread_direct_conv(on: Option<bool>) {
    DIRECT_OVERRIDE.with(|d| d.set(on));
}

/// Output positions per item below which a conv keeps implicit im2col: one product per item would be too small
/// to spread over the threads (im2col batches small items side by side).
const DIRECT_MIN_POSITIONS: usize = 1024;

/// Columns a direct conv may compute and drop ([`DirectGrid`]), as a share of its outputs, for the rule of
/// [`direct_applies`] to choose it.
/// 8%: the neck's 40x40x16 level drops 4.8% on either kernel; 20x20x8 drops 12% on AVX-512 (measured slower
/// direct) and 10% on AVX2 (not measured).
const DIRECT_MAX_EXTRA: f64 = 0.08;

/// Whether a conv runs direct: not pointwise, on the packed kernel (tile width `nr`), and, unless forced (by
/// [`set_thread_direct_conv`] or `GO_N3RDET_DIRECT_CONV`), at least [`DIRECT_MIN_POSITIONS`] output positions
/// per item, and either output rows of whole vectors (a multiple of NR/2 = 8 on AVX2, 16 on AVX-512: every
/// computed column is kept), or a 3D kernel at stride 1 whose [`DirectGrid`] computes at most
/// [`DIRECT_MAX_EXTRA`] more columns than outputs. Dropping columns paid for the 3D convs at stride 1 and not
/// for 2D or strided ones. Any stride (convs whose windows do not overlap never get here: they are pointwise
/// convs of their patches).
/// See docs/architecture.md "The packed GEMM" for what was measured.
fn direct_applies(g: &ConvGeom, nr: usize) -> bool {
    let possible = !g.pointwise() && g.patchwise().is_none() && g.kdim() > 0 && g.p_out() > 0;
    possible
        && DIRECT_OVERRIDE
            .with(|d| d.get())
            .or_else(direct_env)
            .unwrap_or_else(|| {
                let grid = DirectGrid::new(g, nr);
                let extra = grid.columns(g) - g.p_out();
                let volume_stride_1 = g.k[0] > 1 && g.stride == [1, 1, 1];
                g.p_out() >= DIRECT_MIN_POSITIONS
                    && (grid.exact(g)
                        || (volume_stride_1 && extra as f64 <= DIRECT_MAX_EXTRA * g.p_out() as f64))
            })
}

/// `GO_N3RDET_DIRECT_CONV=on|off`: every conv that could run direct does, or none does (for comparing the two
/// paths in one build); unset, [`direct_applies`]'s rule decides.
fn direct_env() -> Option<bool> {
    static CHOICE: std::sync::OnceLock<Option<bool>> = std::sync::OnceLock::new();
    *CHOICE.get_or_init(|| env_switch("GO_N3RDET_DIRECT_CONV"))
}

/// An on/off environment switch: `Some(true)` for "on", `Some(false)` for "off", None when unset or other.
fn env_switch(var: &str) -> Option<bool> {
    match std::env::var(var).as_deref() {
        Ok("on") => Some(true),
        Ok("off") => Some(false),
        _ => None,
    }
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

/// `GO_N3RDET_BROADCAST_CONV=on|off`: every conv that could run as a broadcast product does, or none does;
/// unset, [`broadcast_applies`]'s rule decides.
fn broadcast_env() -> Option<bool> {
    static CHOICE: std::sync::OnceLock<Option<bool>> = std::sync::OnceLock::new();
    *CHOICE.get_or_init(|| env_switch("GO_N3RDET_BROADCAST_CONV"))
}

/// Output channels up to which a conv's forward runs as a broadcast product: each range of position tiles
/// reads its inputs once per panel of 32 channels, where im2col's packed B serves all of them, and all of the
/// weights once, so with many panels the broadcasts and the weights come from L3. Measured on the Zen 5
/// (docs/performance-log.md): every conv of at most 128 channels even or faster (ResNet-18's layer1 and layer2
/// 1.3-1.7x, the neck's 20x20x8 level 1.2-1.35x).
const BROADCAST_MAX_CHANNELS: usize = 128;

/// Weights (bytes) and output positions (of all items) up to which a wider conv's forward also runs as a
/// broadcast product, when it is stride 1 or 3D: with few positions im2col's packing and gathers cost more
/// than the broadcasts' re-reads of the weights. Measured (docs/performance-log.md, broadcast / im2col time):
/// ResNet-18's layer3 (256 channels, 1600 positions, 2.4 MB) 0.83-0.87 forward and 0.84 dX; the neck's 10x10x4
/// level (400 positions) 0.65 for its 128 -> 256 stride-2 conv (3.5 MB) and 0.70 / 0.85 for its 256 -> 256
/// one (7 MB). Left out: ResNet-18's layer4 (9.4 MB) 0.93-0.95 forward but 1.4 dX in a slow hour, its strided
/// 2D convs 1.0-1.2, the neck 256's 256 -> 256 at 25600 positions even, a 256 -> 512 stride-2 3D conv (14 MB)
/// 2x.
const BROADCAST_MAX_WIDE_WEIGHTS: usize = 8 << 20;
/// See [`BROADCAST_MAX_WIDE_WEIGHTS`].
const BROADCAST_MAX_WIDE_POSITIONS: usize = 4096;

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
/// (measured even or faster at all of ResNet-18's and the necks' sizes but the 10x10x4 level's stride-1
/// convs, within 10% there).
pub fn runs_broadcast_weight_gradient(g: &ConvGeom) -> bool {
    broadcast_applies(g, true)
}

/// Whether a conv runs as a broadcast product: on the AVX-512 kernel, not pointwise, and, unless forced (by
/// [`set_thread_broadcast_conv`] or `GO_N3RDET_BROADCAST_CONV`), where `rule` says.
fn broadcast_applies(g: &ConvGeom, rule: bool) -> bool {
    let possible = Kernel::detected() == Some(Kernel::Avx512)
        && !g.pointwise()
        && g.patchwise().is_none()
        && g.kdim() > 0
        && g.p_out() > 0;
    possible
        && BROADCAST_OVERRIDE
            .with(|d| d.get())
            .or_else(broadcast_env)
            .unwrap_or(rule)
}

/// Whether the f32 forward of this conv (and so the input gradient of a same-size one) runs direct on this
/// CPU: the packed kernel is in use and `direct_applies`.
pub fn runs_direct(g: &ConvGeom) -> bool {
    Kernel::detected().is_some_and(|k| direct_applies(g, k.nr()))
}

fn im2col_budget() -> usize {
    BUDGET_OVERRIDE
        .with(|b| b.get())
        .unwrap_or(IM2COL_BUDGET_BYTES)
}

/// The geometry of a 3D convolution over (N, Cin, D, H, W) to (N, Cout, Do, Ho, Wo).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvGeom {
    /// Batch size.
    pub n: usize,
    /// Input channels.
    pub cin: usize,
    /// Output channels.
    pub cout: usize,
    /// Input spatial size (D, H, W).
    pub ins: [usize; 3],
    /// Kernel size.
    pub k: [usize; 3],
    /// Stride.
    pub stride: [usize; 3],
    /// Zero padding on both sides.
    pub pad: [usize; 3],
    /// Output spatial size.
    pub outs: [usize; 3],
}

impl ConvGeom {
    /// Geometry with the output size given by PyTorch's formula floor((n + 2p - k) / s) + 1.
    pub fn new(
        n: usize,
        cin: usize,
        cout: usize,
        ins: [usize; 3],
        k: [usize; 3],
        stride: [usize; 3],
        pad: [usize; 3],
    ) -> Self {
        let mut outs = [0; 3];
        for i in 0..3 {
            assert!(stride[i] > 0, "conv stride must be positive");
            assert!(
                ins[i] + 2 * pad[i] >= k[i],
                "conv: input {:?} padded by {:?} is smaller than kernel {:?}",
                ins,
                pad,
                k
            );
            outs[i] = (ins[i] + 2 * pad[i] - k[i]) / stride[i] + 1;
        }
        Self {
            n,
            cin,
            cout,
            ins,
            k,
            stride,
            pad,
            outs,
        }
    }
    fn kk(&self) -> usize {
        self.k.iter().product()
    }
    /// Rows of the im2col matrix (Cin·kd·kh·kw).
    pub fn kdim(&self) -> usize {
        self.cin * self.kk()
    }
    /// Input positions per channel.
    pub fn p_in(&self) -> usize {
        self.ins.iter().product()
    }
    /// Output positions per channel.
    pub fn p_out(&self) -> usize {
        self.outs.iter().product()
    }
    /// Stride 1 and an output of the input's size (a 3x3 conv with padding 1): output position q reads input
    /// position q + a fixed delta per kernel offset (see `same_size_span`).
    fn same_size(&self) -> bool {
        self.stride == [1, 1, 1] && self.ins == self.outs
    }
    fn pointwise(&self) -> bool {
        self.k == [1, 1, 1] && self.stride == [1, 1, 1] && self.pad == [0, 0, 0]
    }
    /// A conv whose windows do not overlap (no padding, each kernel extent at most its stride, not pointwise):
    /// a ResNet's or the neck's strided 1x1 downsample, or the 2x2x2 / stride-2 conv whose adjoint is the
    /// neck's transposed conv. It is the pointwise conv of its patches ([`patches`]: each input element in at
    /// most one window, so im2col is a rearrangement), whose geometry this returns: cin·kk input channels at
    /// the output positions.
    fn patchwise(&self) -> Option<ConvGeom> {
        let disjoint = (0..3).all(|a| self.k[a] <= self.stride[a]);
        (disjoint && self.pad == [0, 0, 0] && !self.pointwise()).then(|| {
            ConvGeom::new(
                self.n,
                self.cin * self.kk(),
                self.cout,
                self.outs,
                [1; 3],
                [1; 3],
                [0; 3],
            )
        })
    }
    /// Columns per im2col tile for element type T.
    pub fn tile_cols<T>(&self) -> usize {
        let per_col = self.kdim() * std::mem::size_of::<T>();
        // not capped at one item's positions: a budget of several items batches them side by side
        (im2col_budget() / per_col.max(1)).max(1)
    }
    /// Multiply-adds ×2 of the forward pass.
    pub fn flops(&self) -> f64 {
        2.0 * (self.n * self.cout * self.p_out() * self.kdim()) as f64
    }
}

/// One run of output positions along a row: columns j..j+run of the tile, output row (oz, oy), starting at
/// output x = ox.
struct Run {
    j: usize,
    oz: usize,
    oy: usize,
    ox: usize,
    run: usize,
}

/// Splits tile columns p0..p0+cols into runs along output rows.
fn runs(g: &ConvGeom, p0: usize, cols: usize) -> Vec<Run> {
    let [_, ho, wo] = g.outs;
    let (mut ox, mut oy, mut oz) = (p0 % wo, (p0 / wo) % ho, p0 / (wo * ho));
    let mut out = Vec::with_capacity(cols / wo.max(1) + 2);
    let mut j = 0;
    while j < cols {
        let run = (wo - ox).min(cols - j);
        out.push(Run { j, oz, oy, ox, run });
        j += run;
        ox = 0;
        oy += 1;
        if oy == ho {
            oy = 0;
            oz += 1;
        }
    }
    out
}

/// For kernel offset (kz, ky, kx) and a run, the input row start (if the row is inside the input) and the
/// sub-range [t_lo, t_hi) of the run whose input x is inside; input x of position t is ix0 + t·sx.
#[inline]
fn run_span(
    g: &ConvGeom,
    r: &Run,
    kz: usize,
    ky: usize,
    kx: usize,
) -> Option<(usize, isize, usize, usize)> {
    let [di, hi, wi] = g.ins;
    let iz = (r.oz * g.stride[0] + kz) as isize - g.pad[0] as isize;
    let iy = (r.oy * g.stride[1] + ky) as isize - g.pad[1] as isize;
    if iz < 0 || iz >= di as isize || iy < 0 || iy >= hi as isize {
        return None;
    }
    let base = (iz as usize * hi + iy as usize) * wi;
    let sx = g.stride[2] as isize;
    let ix0 = (r.ox * g.stride[2] + kx) as isize - g.pad[2] as isize;
    // t_lo = first t with ix0 + t sx >= 0; t_hi = first t with ix0 + t sx >= wi. Stride 1 (most convs) needs
    // no division: this runs once per im2col row and output row, and the two divisions showed in profiles.
    let (t_lo, t_hi) = if sx == 1 {
        ((-ix0).max(0) as usize, (wi as isize - ix0).max(0) as usize)
    } else {
        // ceil(a / sx) for a > 0; stride 2 (every strided conv of the presets) by a shift
        let up = |a: isize| {
            if sx == 2 {
                (a + 1) >> 1
            } else {
                (a + sx - 1) / sx
            }
        };
        let lo = if ix0 >= 0 { 0 } else { up(-ix0) };
        let hi = if ix0 >= wi as isize {
            0
        } else {
            up(wi as isize - ix0)
        };
        (lo as usize, hi as usize)
    };
    Some((
        base,
        ix0,
        t_lo.min(r.run),
        t_hi.min(r.run).max(t_lo.min(r.run)),
    ))
}

fn kernel_offsets(g: &ConvGeom, rem: usize) -> (usize, usize, usize) {
    let [_, k1, k2] = g.k;
    (rem / (k1 * k2), (rem / k2) % k1, rem % k2)
}

/// Output positions p0..p0+cols of batch item `b`, at column `off` of a chunk.
struct Seg {
    b: usize,
    p0: usize,
    cols: usize,
    off: usize,
}

/// Output positions from which each item of a pointwise conv is its own product (`cargo bench --bench layers --
/// resnet50`: ResNet-50's 1x1 convs of 2700 and 690 positions per view, forward + dX + dW, 4.21 → 3.64–3.83 s
/// in all; at 180 and 300 positions one product per item was no faster, docs/architecture.md "The packed GEMM").
const POINTWISE_PER_ITEM: usize = 512;

/// The column chunks one convolution is computed in, each at most `tile` columns wide: an item's positions
/// in tiles when they are many, or several whole items side by side when they are few (deep layers with few
/// positions per view then still make one wide product, parallel across views). The plan depends only on
/// the geometry and the budget, not on the thread count.
fn chunks(g: &ConvGeom, tile: usize) -> Vec<(usize, Vec<Seg>)> {
    let p = g.p_out();
    let mut out = Vec::new();
    if p == 0 {
        return out;
    }
    // a pointwise conv of large items reads its operands in place, one product per item: side by side they
    // would be copied in and out (gather, scatter) for nothing
    let side_by_side = !(g.pointwise() && p >= POINTWISE_PER_ITEM);
    if 2 * p <= tile && side_by_side {
        let per = tile / p;
        for b0 in (0..g.n).step_by(per) {
            let items = per.min(g.n - b0);
            let segs = (0..items)
                .map(|i| Seg {
                    b: b0 + i,
                    p0: 0,
                    cols: p,
                    off: i * p,
                })
                .collect();
            out.push((items * p, segs));
        }
    } else {
        for b in 0..g.n {
            for p0 in (0..p).step_by(tile) {
                let cols = tile.min(p - p0);
                out.push((
                    cols,
                    vec![Seg {
                        b,
                        p0,
                        cols,
                        off: 0,
                    }],
                ));
            }
        }
    }
    out
}

/// The im2col matrix of one chunk (kdim × width) over `x` (n × cin × p_in): row r is input channel and kernel
/// offset (c, kz, ky, kx), column j an output position of one of the chunk's segments. Its rows are produced
/// on demand, whole (the stored im2col of f64 and the faer fallback) or in pieces straight into the packed
/// GEMM's B panels (f32: no kdim × width buffer is written and read back).
struct Im2col<'a, T> {
    x: &'a [T],
    g: &'a ConvGeom,
    segs: &'a [Seg],
    /// Each segment's runs along output rows, in increasing column order.
    runs: Vec<Vec<Run>>,
    /// For a chunk of whole small items ([`GATHER_MAX_POSITIONS`]): per kernel offset and chunk column, the
    /// element of x read for input channel 0 (channel c reads c·p_in further on), or `u32::MAX` for the
    /// padding (`kk × width`). Each row is then one indexed copy instead of runs and padding passes of a few
    /// floats each.
    gather: Option<Vec<u32>>,
    /// The chunk's width (its columns).
    width: usize,
    /// The chunk's columns in tap order ([`TapOrder`]), or None: in segment order.
    order: Option<&'a TapOrder>,
    /// For a strided conv in f32 that is not gathered: its input split into phases, from which each output
    /// row of an im2col row is one contiguous copy ([`Phased`]).
    phased: Option<&'a Phased>,
}

/// A strided conv's zero-padded input split into its stride's phases ([`Phases`]), for the items of one
/// chunk, with the offsets of [`Phases::windows`] for runs of one output row: im2col row r at output (oz, oy,
/// ox) of item b is `data[(b - items.start)·cin·channel + rows[r] + starts[oz·Ho + oy] + ox]`. Each output row
/// of an im2col row is then one contiguous copy, with no padding to clear and no stride to follow (the strided
/// rows were made a run of Wo at a time, element by element or by shuffles, and took half of a stride-2 3D
/// conv's forward). Only a chunk's items are split at a time, so the copy stays within the im2col budget's
/// order of size rather than that of the whole input.
struct Phased {
    xq: Phases,
    rows: Vec<usize>,
    starts: Vec<usize>,
    items: std::ops::Range<usize>,
}

/// The [`Phased`] input of the chunk being computed, made anew when a chunk reaches other items.
struct PhasedChunks<'x> {
    /// x in f32, for a strided conv with a kernel of more than one tap (None: rows made from x itself).
    x: Option<&'x [f32]>,
    cur: Option<Phased>,
}

impl<'x> PhasedChunks<'x> {
    /// For conv `g` over `x`: phases only in f32, at a stride, and for a kernel of more than one tap (the
    /// convs whose windows do not overlap are pointwise convs of their patches instead).
    fn new<T: Float>(x: &'x [T], g: &ConvGeom) -> Self {
        let strided = g.stride != [1, 1, 1] && g.kk() > 1;
        PhasedChunks {
            x: as_f32(x).filter(|_| strided),
            cur: None,
        }
    }

    /// The phases of chunk `segs`'s items, or None when the chunk is gathered (its taps skipped) or the conv
    /// takes no phases.
    fn get(&mut self, g: &ConvGeom, segs: &[Seg]) -> Option<&Phased> {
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
    fn fill(&self, g: &ConvGeom, b: usize, r: usize, q0: usize, dst: &mut [f32]) {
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
struct TapOrder {
    /// The conv's [`gather_table`], from which the order was made (the chunk's gather index is built from it).
    table: Vec<u32>,
    /// Per column: its segment and the output position it holds.
    cols: Vec<(u32, u32)>,
    /// Per column: bit r set when kernel offset r reads inside the input.
    taps: Vec<u64>,
}

/// The tap order of a chunk over an input of `len` elements, or None when the chunk is not gathered
/// ([`gathered`]), has more than 64 kernel offsets, or reads no padding. Columns sort by tap count (most
/// first), then tap set, segment and position: a fixed order that depends only on the geometry.
fn tap_order(g: &ConvGeom, segs: &[Seg], len: usize) -> Option<TapOrder> {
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
fn gathered(g: &ConvGeom, segs: &[Seg], len: usize) -> bool {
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

/// For a stride-1 conv whose output has the input's size, output position q reads input position q + delta,
/// with a fixed delta per kernel offset `k`. For output positions q0..q0+len: the input channel's range
/// `c0..c0 + (i1 - i0)` that corresponds to positions `q0 + i0..q0 + i1` (the rest falls before or after the
/// channel). Positions inside the range may still read the padding; [`zero_padding`] clears those.
fn same_size_span(g: &ConvGeom, q0: usize, len: usize, k: [usize; 3]) -> (usize, usize, usize) {
    let [d, h, w] = g.ins.map(|v| v as isize);
    let [dz, dy, dx] = [0, 1, 2].map(|i| k[i] as isize - g.pad[i] as isize);
    let start = q0 as isize + (dz * h + dy) * w + dx;
    let (len, vol) = (len as isize, d * h * w);
    let (c0, c1) = (start.clamp(0, vol), (start + len).clamp(0, vol));
    let i0 = (c0 - start).clamp(0, len);
    (
        c0 as usize,
        i0 as usize,
        (c1 - start).clamp(i0, len) as usize,
    )
}

/// Along axis i of size n, the output indices [max(-o, 0), min(n - o, n)) read inside the input, o = k - pad.
fn valid_range(g: &ConvGeom, i: usize, n: usize, k: usize) -> (usize, usize) {
    let (n, o) = (n as isize, k as isize - g.pad[i] as isize);
    ((-o).clamp(0, n) as usize, (n - o).clamp(0, n) as usize)
}

/// Zeroes the entries of `dst` (output positions `q0..`) whose input position for kernel offset `k` lies in
/// the padding, for a conv as in [`same_size_span`]: whole planes and the first or last rows of each plane by
/// fills, the first or last columns of every row by one strided pass per column (a pad's width, usually one).
fn zero_padding<T: Float>(g: &ConvGeom, q0: usize, k: [usize; 3], dst: &mut [T]) {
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
    fn new(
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
    fn fill_row(&self, r: usize, cols: std::ops::Range<usize>, dst: &mut [T]) {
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
    fn store(&self, width: usize, col: &mut [T]) {
        col[..self.g.kdim() * width]
            .par_chunks_mut(width)
            .enumerate()
            .for_each(|(r, row)| self.fill_row(r, 0..width, row));
    }
}

/// `out[k] = src[first + k·sx]` (an im2col row of a strided conv, or one phase of an input row): for stride 2 in
/// f32 on AVX2, 8 outputs from each 16 floats of src by one shuffle and one lane permute ([`deinterleave_avx2`],
/// the even or the odd lanes of the 16 from `first` rounded down to even); the rest one by one.
fn copy_strided<T: Float>(src: &[T], first: usize, sx: usize, out: &mut [T]) {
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
/// the scalar loop of [`Im2col::fill_row`]. On the AVX-512 Xeon the row filling went from 8.3% to 6.7% of the
/// ResNet-18 piece's samples (docs/architecture.md "The packed GEMM", convolutions); AMD's Zen 3 gathers were
/// slower than scalar loads.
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

/// Adds the columns `dcol` (kdim × width) of the chunk's segments back into the input gradient `dx`
/// (n × cin × p_in).
///
/// For a conv as in [`same_size_span`], the entries of `dcol` that belong to the padding are first zeroed in
/// place (they are not needed), so that each row adds into dx as one contiguous shifted range.
fn col2im_add<T: Float>(dcol: &mut [T], g: &ConvGeom, segs: &[Seg], width: usize, dx: &mut [T]) {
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
fn gather_segments<T: Float>(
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
fn scatter_segments<T: Float>(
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
fn scatter_columns<T: Float>(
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

/// The patches of a conv whose windows do not overlap ([`ConvGeom::patchwise`]): x (n, cin, p_in) as (n,
/// cin·kk, p_out), row c·kk + r holding tap r of every output's window in channel c (im2col's matrix, each
/// input element at most once; for a strided 1x1 conv, the input at the output positions).
fn patches<T: Float>(x: &[T], g: &ConvGeom) -> Vec<T> {
    let (kk, p, [.., ow], sx) = (g.kk(), g.p_out(), g.outs, g.stride[2]);
    par_filled(g.n * g.cin * kk * p, kk * p, |c, o: &mut [T]| {
        let xc = &x[c * g.p_in()..(c + 1) * g.p_in()];
        window_rows(g, |q, i| {
            let (dst, src) = (&mut o[q..q + ow], &xc[i..i + (ow - 1) * sx + 1]);
            for (x, d) in dst.iter_mut().enumerate() {
                *d = src[x * sx];
            }
        })
    })
}

/// The adjoint of [`patches`]: `xs` (n, cin·kk, p_out) written back at the input positions it was read from,
/// in a zero (n, cin, p_in) (inputs in no window keep a zero gradient).
fn unpatch<T: Float>(xs: &[T], g: &ConvGeom) -> Vec<T> {
    let (kk, p, [.., ow], sx) = (g.kk(), g.p_out(), g.outs, g.stride[2]);
    par_filled(g.n * g.cin * g.p_in(), g.p_in(), |c, o: &mut [T]| {
        let sc = &xs[c * kk * p..(c + 1) * kk * p];
        window_rows(g, |q, i| {
            let (dst, src) = (&mut o[i..i + (ow - 1) * sx + 1], &sc[q..q + ow]);
            for (x, &v) in src.iter().enumerate() {
                dst[x * sx] = v;
            }
        })
    })
}

/// Calls `f(q, i)` for each row of a conv's patches ([`patches`], a conv whose windows do not overlap:
/// [`ConvGeom::patchwise`]): the row's first element is at q = r·p_out + (its first output position) in the
/// patches of one channel, for kernel offset r (flat, as im2col's rows), and reads input positions i, i + sx,
/// … of the channel, one per output along x.
fn window_rows(g: &ConvGeom, mut f: impl FnMut(usize, usize)) {
    let ([_, h, w], [od, oh, ow], [sz, sy, _], [kz, ky, kx]) = (g.ins, g.outs, g.stride, g.k);
    let taps = (0..kz).flat_map(|a| (0..ky).flat_map(move |b| (0..kx).map(move |c| (a, b, c))));
    for (r, (tz, ty, tx)) in taps.enumerate() {
        let mut q = r * g.p_out();
        for z in 0..od {
            for y in 0..oh {
                f(q, ((z * sz + tz) * h + y * sy + ty) * w + tx);
                q += ow;
            }
        }
    }
}

/// The chunk's one segment when it is a plain column range of one item.
fn single(segs: &[Seg]) -> Option<&Seg> {
    (segs.len() == 1).then(|| &segs[0])
}

/// `C (+)= A · col` (or `A · colᵀ` when `transposed`) for the chunk's im2col matrix `col` of `x` (its columns
/// in `order` if given), `epi` (bias, ReLU) applied in the store. For f32 on the packed kernel the im2col rows
/// go straight into the GEMM's B panels; otherwise `col` is stored in `buf` first. Both give the same bits.
#[allow(clippy::too_many_arguments)]
fn mul_im2col<T: Float>(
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

/// The zero-padded input of a direct conv split into its stride's phases: per axis, padded position i (of
/// Dp = D + 2·pad) goes to phase i % s at index i / s, so an item's channel holds `sz·sy·sx` phase volumes of
/// Dq x Hq x Wq (Dq = ceil(Dp / sz), ...), phase (qz, qy, qx) at (qz·sy + qy)·sx + qx. With stride 1 there is
/// one phase, the padded input itself.
struct Phases {
    /// (n, cin, phases, Dq, Hq, Wq), then `slack` zeros.
    data: Vec<f32>,
    /// Dq, Hq, Wq.
    dims: [usize; 3],
    /// The stride (phases per axis).
    stride: [usize; 3],
    /// Floats per channel (all its phases).
    channel: usize,
}

impl Phases {
    /// The phases of `x` for `g`, with `slack` zeros after the last item (the reads of a direct conv's last
    /// tiles past its last run).
    fn new(x: &[f32], g: &ConvGeom, slack: usize) -> Self {
        Self::shape(g).filled(x, g, slack)
    }

    /// The layout alone (no data yet): enough for [`Phases::windows`] and [`Phases::offset`].
    fn shape(g: &ConvGeom) -> Self {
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
    fn filled(mut self, x: &[f32], g: &ConvGeom, slack: usize) -> Self {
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
    fn offset(&self, i: [usize; 3]) -> usize {
        let ([_, hq, wq], s) = (self.dims, self.stride);
        let vol = self.dims.iter().product::<usize>();
        let phase = (i[0] % s[0] * s[1] + i[1] % s[1]) * s[2] + i[2] % s[2];
        phase * vol + ((i[0] / s[0]) * hq + i[1] / s[1]) * wq + i[2] / s[2]
    }

    /// Where each im2col row starts for output position 0 ([`Phases::row_offset`]), and where each run of
    /// `rows_per_run` output rows starts past that: the run holding output row (oz, oy) (oy a multiple of
    /// `rows_per_run`, which is 1 or Ho) at `(oz·Hq + oy)·Wq`. Row r at output (oz, oy, ox) is then `rows[r] +
    /// starts[run] + (oy % rows_per_run)·Wq + ox` (a [`Shifted`]'s offsets).
    fn windows(&self, g: &ConvGeom, rows_per_run: usize) -> (Vec<usize>, Vec<usize>) {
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
    fn row_offset(&self, c: usize, k: [usize; 3]) -> usize {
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
struct DirectGrid {
    /// Columns from one output row to the next inside a run.
    pitch: usize,
    /// Columns per run: a whole number of vectors.
    run: usize,
    /// Output rows per run: 1 or Ho.
    rows_per_run: usize,
}

impl DirectGrid {
    /// The layout of the two that computes fewer columns for vectors of `nr / 2` floats.
    fn new(g: &ConvGeom, nr: usize) -> Self {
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
    fn columns(&self, g: &ConvGeom) -> usize {
        g.outs[0] * g.outs[1] / self.rows_per_run * self.run
    }

    /// Every computed column is an output: the product writes the output itself.
    fn exact(&self, g: &ConvGeom) -> bool {
        self.columns(g) == g.p_out()
    }

    /// Copies one item's kept columns from `wide` (rows of [`DirectGrid::columns`]) to `y` (rows of P_out).
    fn compact<T: Float>(&self, g: &ConvGeom, wide: &[T], y: &mut [T]) {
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

/// A convolution without im2col (docs/architecture.md "The packed GEMM", direct convolutions). The input is
/// zero-padded once and split into its stride's phases ([`Phases`]): output position (oz, oy, ox) reads, for
/// kernel offset (kz, ky, kx), padded position (oz·sz + kz, ...), which is phase (kz % sz, ...) at (oz + kz /
/// sz, ...). Row (c, kz, ky, kx) of the im2col matrix is then a shifted window of one phase, the same for every
/// output row, so the GEMM reads it in place ([`Shifted`]): one product per item, `rows` from
/// [`Phases::row_offset`] and the runs of a [`DirectGrid`]. Same sums in the same order as im2col, so the same
/// bits. None when the conv does not run direct ([`direct_applies`]) or T is not f32 on the packed kernel.
fn conv_direct<T: Float>(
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

/// A convolution as a broadcast product ([`broadcast_conv`]): the input zero-padded and split into its
/// stride's phases ([`Phases`]) once, output position (oz, oy, ox) reading im2col row r at `rows[r] + (oz·Hq +
/// oy)·Wq + ox` of its item's phases. No column is computed and dropped, and no im2col row is made. The same
/// sums in the same order as im2col's packed GEMM. `weights` lays the weights (cout x kdim) out as panels, only
/// when the product runs. None unless T is f32 and [`runs_broadcast`].
fn conv_broadcast<T: Float>(
    x: &[T],
    weights: impl FnOnce() -> ChannelPanels,
    epi: RowEpilogue<T>,
    g: &ConvGeom,
) -> Option<Vec<T>> {
    let x32 = as_f32(x)?;
    if !runs_broadcast(g) {
        return None;
    }
    let xq = Phases::new(x32, g, 0);
    let (rows, starts) = xq.windows(g, 1);
    let y = broadcast_conv(
        &weights(),
        &xq.data,
        g.cin * xq.channel,
        &rows,
        &output_origins(g, &starts),
        g.n,
        epi.packed(),
        pool_is_parallel(),
    );
    from_f32_vec(y)
}

/// Where each output position's window starts in its item's phases (`starts` of [`Phases::windows`] for runs
/// of one output row): `(oz·Hq + oy)·Wq + ox`, in output order.
fn output_origins(g: &ConvGeom, starts: &[usize]) -> Vec<usize> {
    let wo = g.outs[2];
    (0..g.p_out()).map(|o| starts[o / wo] + o % wo).collect()
}

/// Whether products spread over the rayon pool (it has more than one thread).
fn pool_is_parallel() -> bool {
    !matches!(gemm_par(), faer::Par::Seq)
}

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
fn conv_forward_lhs<T: Float>(x: &[T], lhs: &Lhs<T>, epi: RowEpilogue<T>, g: &ConvGeom) -> Vec<T> {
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

/// The input gradient of a conv that is not same-size (the strided convs, and so the forward of a transposed
/// conv) as broadcast products ([`broadcast_conv`]), one per phase of the input, with no dcol buffer and no
/// col2im (docs/architecture.md "The packed GEMM", broadcast convolutions). Along an axis of stride s, input
/// position i (padded u = i + p = s·t + f) is reached only by the taps r = f + s·m, from output t - m:
/// dX[c, i] = Σ_o Σ_m w[o, c, f + s·m] · dY[o, t - m]. For each phase f the positions of that phase are the
/// tiles' positions (window origin t in dY zero-padded by `pad`), the rows (o, m) the reduction, the channels
/// c the vectors; the result is scattered to the phase's places in dX. None unless both channel counts are at
/// most [`BROADCAST_MAX_CHANNELS`] (cin the product's channels, cout·taps its reduction, over a dY that the
/// tiles reread: with 256 output channels, ResNet-18's layer3.0.conv1 and the neck's down2.conv0 ran 1.2x and
/// 1.7x slower than on col2im), on the AVX-512 kernel, T is f32, and `broadcast_applies`.
fn conv_backward_data_broadcast<T: Float>(dy: &[T], w: &[T], g: &ConvGeom) -> Option<Vec<T>> {
    let (dy32, w32) = (as_f32(dy)?, as_f32(w)?);
    let rule = g.cin <= BROADCAST_MAX_CHANNELS && g.cout <= BROADCAST_MAX_CHANNELS;
    if g.same_size() || !broadcast_applies(g, rule) {
        return None;
    }
    let (s, k, p, ins) = (g.stride, g.k, g.pad, g.ins);
    // enough zeros on each side of dY for the lowest tap (t - m ≥ -(⌈k/s⌉ - 1)) and the last input (t ≤ last)
    let pad = [0, 1, 2].map(|a| {
        let last = (ins[a] - 1 + p[a]) / s[a];
        (k[a].div_ceil(s[a]) - 1).max((last + 1).saturating_sub(g.outs[a]))
    });
    let gy = ConvGeom::new(g.n, g.cout, g.cout, g.outs, [1, 1, 1], [1, 1, 1], pad);
    let yq = Phases::new(dy32, &gy, 0);
    let [_, hq, wq] = yq.dims;
    let (kk, pin) = (g.kk(), g.p_in());
    let par = pool_is_parallel();
    // each phase's places in an item's dX and its products there, written into dX at the end plane by plane
    // (phase by phase, each pass touched every cache line of dX: 8 read-modify-write passes in 3D at stride 2)
    let mut products: Vec<(Vec<usize>, Vec<f32>)> = Vec::new();
    for phase in 0..s.iter().product::<usize>() {
        let f = [phase / (s[1] * s[2]), phase / s[2] % s[1], phase % s[2]];
        // taps of the phase per axis, and its input indices
        let taps = [0, 1, 2].map(|a| k[a].saturating_sub(f[a]).div_ceil(s[a]));
        let idx = [0, 1, 2].map(|a| {
            (0..ins[a])
                .filter(|&i| (i + p[a]) % s[a] == f[a])
                .collect::<Vec<_>>()
        });
        if taps.contains(&0) || idx.iter().any(Vec::is_empty) {
            continue; // no tap reaches these inputs: their gradient stays zero
        }
        let (mut pos, mut dst) = (Vec::new(), Vec::new());
        for &iz in &idx[0] {
            for &iy in &idx[1] {
                for &ix in &idx[2] {
                    let t = [0, 1, 2].map(|a| ([iz, iy, ix][a] + p[a]) / s[a]);
                    pos.push((t[0] * hq + t[1]) * wq + t[2]);
                    dst.push((iz * ins[1] + iy) * ins[2] + ix);
                }
            }
        }
        let sub = taps.iter().product::<usize>();
        let step = |q: usize| {
            let r = q % sub;
            (
                q / sub,
                [r / (taps[1] * taps[2]), r / taps[2] % taps[1], r % taps[2]],
            )
        };
        let rows: Vec<usize> = (0..g.cout * sub)
            .map(|q| {
                let (o, m) = step(q);
                o * yq.channel + ((pad[0] - m[0]) * hq + pad[1] - m[1]) * wq + pad[2] - m[2]
            })
            .collect();
        let weights = ChannelPanels::from_fn(g.cin, g.cout * sub, |c, q| {
            let (o, m) = step(q);
            let r = [0, 1, 2].map(|a| f[a] + s[a] * m[a]);
            w32[(o * g.cin + c) * kk + (r[0] * k[1] + r[1]) * k[2] + r[2]]
        });
        let y = broadcast_conv(
            &weights,
            &yq.data,
            g.cout * yq.channel,
            &rows,
            &pos,
            g.n,
            Default::default(),
            par,
        );
        products.push((dst, y));
    }
    // input positions that no phase reaches stay zero
    let dx = par_filled(g.n * g.cin * pin, pin, |plane, d: &mut [T]| {
        let d = as_f32_mut(d).expect("T is f32: checked on entry");
        for (dst, y) in &products {
            let v = &y[plane * dst.len()..(plane + 1) * dst.len()];
            dst.iter().zip(v).for_each(|(&i, &x)| d[i] = x);
        }
    });
    Some(dx)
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

/// The weight gradient as a broadcast product ([`broadcast_conv`], docs/architecture.md "The packed GEMM",
/// broadcast convolutions) with the roles of positions and taps exchanged: dWᵀ's tile is 12 im2col rows
/// (taps) x 32 output channels, and the reduction runs over the output positions of all items. Step q (item
/// b, position o) broadcasts, for each tap r of the tile, the input `rows[r] + b·item + (oz·Hq + oy)·Wq + ox`
/// of the phases, and loads dY's 32 channels at q (dY repacked position-major once). Stored transposed, the
/// tile is 32 channel rows of 12 taps: dW itself. The sums run over the k blocks of positions at multiples of
/// KC, so the bits differ from the im2col path's (they do not depend on the thread count). None unless
/// [`runs_broadcast_weight_gradient`] and T is f32.
fn conv_backward_weight_broadcast<T: Float>(x: &[T], dy: &[T], g: &ConvGeom) -> Option<Vec<T>> {
    let (x32, dy32) = (as_f32(x)?, as_f32(dy)?);
    if !runs_broadcast_weight_gradient(g) {
        return None;
    }
    let p = g.p_out();
    let xq = Phases::new(x32, g, 0);
    let (rows, starts) = xq.windows(g, 1);
    let (item, origins) = (g.cin * xq.channel, output_origins(g, &starts));
    let steps: Vec<usize> = (0..g.n * p)
        .map(|q| (q / p) * item + origins[q % p])
        .collect();
    let dyt = ChannelPanels::from_items(dy32, g.n, g.cout, p);
    let dw = broadcast_conv(
        &dyt,
        &xq.data,
        0,
        &steps,
        &rows,
        1,
        Default::default(),
        pool_is_parallel(),
    );
    from_f32_vec(dw)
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

#[cfg(test)]
mod tests {
    use super::*;

    /// ResNet-18's layer4 at 20 views of 4x5 positions: the default budget puts all 20 views side by side in
    /// one chunk of 400 columns (not 20 chunks of 20, as when the tile was capped at one view's positions).
    #[test]
    fn small_views_share_one_chunk_and_large_pointwise_items_do_not() {
        let g = ConvGeom::new(20, 512, 512, [1, 4, 5], [1, 3, 3], [1, 1, 1], [0, 1, 1]);
        let plan = chunks(&g, g.tile_cols::<f32>());
        assert_eq!(plan.len(), 1);
        let (width, segs) = &plan[0];
        assert_eq!(*width, 400);
        assert_eq!(segs.len(), 20);
        assert!(
            segs.iter()
                .enumerate()
                .all(|(i, s)| s.b == i && s.off == 20 * i && s.cols == 20)
        );
        // a view with more positions than the budget's tile is cut into tiles of that view alone
        let big = ConvGeom::new(2, 64, 64, [40, 40, 16], [3, 3, 3], [1, 1, 1], [1, 1, 1]);
        let tile = big.tile_cols::<f32>();
        assert!(tile < big.p_out());
        let plan = chunks(&big, tile);
        assert_eq!(plan.len(), 2 * big.p_out().div_ceil(tile));
        assert!(plan.iter().all(|(w, segs)| segs.len() == 1 && *w <= tile));
        // pointwise: items of POINTWISE_PER_ITEM positions or more are one product each, smaller ones side by
        // side (ResNet-50's layer2 1x1 at 45x60, ResNet-18's layer2 downsample at 15x20)
        let r50 = ConvGeom::new(8, 512, 128, [1, 45, 60], [1, 1, 1], [1, 1, 1], [0, 0, 0]);
        let plan = chunks(&r50, r50.tile_cols::<f32>());
        assert_eq!(plan.len(), 8);
        assert!(plan.iter().enumerate().all(|(b, (w, segs))| *w == 2700
            && segs.len() == 1
            && segs[0].b == b
            && segs[0].p0 == 0));
        let r18 = ConvGeom::new(20, 64, 128, [1, 15, 20], [1, 1, 1], [1, 1, 1], [0, 0, 0]);
        assert!(r18.p_out() < POINTWISE_PER_ITEM);
        let plan = chunks(&r18, r18.tile_cols::<f32>());
        assert!(plan.len() < 20 && plan.iter().all(|(_, segs)| segs.len() > 1));
    }

    /// The direct grid of the neck's and ResNet-18's convs on AVX-512 (vectors of 16): rows of 80 are whole
    /// vectors; rows of 40 and 20 run a plane at a time over the padded width (42, and 21 for the stride-2
    /// phases), and the rule takes a grid that drops columns for 3D kernels at stride 1 that drop at most
    /// 8%.
    #[test]
    fn direct_grids_drop_few_columns_and_the_rule_follows_them() {
        let g = |n, cin, cout, ins: [usize; 3], k: usize, s: usize| {
            let (kd, pd) = if ins[0] == 1 { (1, 0) } else { (k, k / 2) };
            let sd = if ins[0] == 1 { 1 } else { s };
            ConvGeom::new(
                n,
                cin,
                cout,
                ins,
                [kd, k, k],
                [sd, s, s],
                [pd, k / 2, k / 2],
            )
        };
        let stem = g(20, 3, 64, [1, 120, 160], 7, 2);
        let grid = DirectGrid::new(&stem, 32);
        assert_eq!((grid.pitch, grid.run, grid.rows_per_run), (80, 80, 1));
        assert!(grid.exact(&stem) && direct_applies(&stem, 32));
        // the neck's first level at 40x40x16: 40 rows of 42, 1680 columns a plane (105 vectors), 2 in 42
        // dropped; any channel count
        for (cin, cout) in [(64, 64), (256, 256), (256, 128)] {
            let neck = g(1, cin, cout, [16, 40, 40], 3, 1);
            let grid = DirectGrid::new(&neck, 32);
            assert_eq!((grid.pitch, grid.run, grid.rows_per_run), (42, 1680, 40));
            assert_eq!(grid.columns(&neck), 16 * 1680);
            assert!(direct_applies(&neck, 32));
        }
        // the stride-2 conv into 20x20x8: phases 21 wide, 420 columns rounded up to 432; strided: im2col
        let down = g(1, 64, 128, [16, 40, 40], 3, 2);
        let grid = DirectGrid::new(&down, 32);
        assert_eq!((grid.pitch, grid.run, grid.rows_per_run), (21, 432, 20));
        assert!(!direct_applies(&down, 32));
        // 128 -> 128 at 20x20x8: 448 columns a plane for 400 outputs (12% dropped): im2col
        let mid = g(1, 128, 128, [8, 20, 20], 3, 1);
        assert_eq!(DirectGrid::new(&mid, 32).columns(&mid), 8 * 448);
        assert!(!direct_applies(&mid, 32));
        // on AVX2 (vectors of 8) the same level drops 10% (440 columns a plane): im2col too
        assert_eq!(DirectGrid::new(&mid, 16).columns(&mid), 8 * 440);
        assert!(!direct_applies(&mid, 16));
        // 2D rows of 40 (ResNet-18's layer1) and 60 (ResNet-50's layer2): few columns dropped, but 2D: im2col
        let r18 = g(20, 64, 64, [1, 30, 40], 3, 1);
        assert_eq!(DirectGrid::new(&r18, 32).columns(&r18), 1264);
        let r50 = g(8, 128, 128, [1, 45, 60], 3, 1);
        assert!(DirectGrid::new(&r50, 32).columns(&r50) * 100 <= r50.p_out() * 104);
        assert!(!direct_applies(&r18, 32) && !direct_applies(&r50, 32));
        // compacting keeps columns oy·42 + ox of each plane, ox < 40
        let small = g(1, 1, 2, [2, 40, 40], 3, 1);
        let grid = DirectGrid::new(&small, 32);
        let cols = grid.columns(&small);
        let wide: Vec<f32> = (0..2 * cols).map(|i| i as f32).collect();
        let mut y = vec![0.0f32; 2 * small.p_out()];
        grid.compact(&small, &wide, &mut y);
        for (c, z, oy, ox) in [(0, 0, 0, 0), (0, 0, 1, 0), (1, 1, 39, 39), (1, 0, 7, 3)] {
            let want = c * cols + z * grid.run + oy * 42 + ox;
            assert_eq!(y[c * 3200 + z * 1600 + oy * 40 + ox], want as f32);
        }
    }
}
