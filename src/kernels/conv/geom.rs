//! The geometry of a 3D convolution (2D is 3D with a depth of 1): sizes, strides, padding, and the shapes
//! derived from them.

pub use crate::kernels::tuning::IM2COL_BUDGET_BYTES;

thread_local! {
    static BUDGET_OVERRIDE: std::cell::Cell<Option<usize>> = const { std::cell::Cell::new(None) };
}

/// Overrides the im2col tile budget for convolutions called from this thread (tests use it to force many
/// tiles on small inputs); `None` restores [`IM2COL_BUDGET_BYTES`].
pub fn set_thread_im2col_budget(bytes: Option<usize>) {
    BUDGET_OVERRIDE.with(|b| b.set(bytes));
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
    pub(super) fn kk(&self) -> usize {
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
    pub(super) fn same_size(&self) -> bool {
        self.stride == [1, 1, 1] && self.ins == self.outs
    }
    pub(super) fn pointwise(&self) -> bool {
        self.k == [1, 1, 1] && self.stride == [1, 1, 1] && self.pad == [0, 0, 0]
    }
    /// A conv whose windows do not overlap (no padding, each kernel extent at most its stride, not pointwise):
    /// a ResNet's or the neck's strided 1x1 downsample, or the 2x2x2 / stride-2 conv whose adjoint is the
    /// neck's transposed conv. It is the pointwise conv of its patches ([`patches`]: each input element in at
    /// most one window, so im2col is a rearrangement), whose geometry this returns: cin·kk input channels at
    /// the output positions.
    pub(super) fn patchwise(&self) -> Option<ConvGeom> {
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

pub(super) fn kernel_offsets(g: &ConvGeom, rem: usize) -> (usize, usize, usize) {
    let [_, k1, k2] = g.k;
    (rem / (k1 * k2), (rem / k2) % k1, rem % k2)
}

/// For a stride-1 conv whose output has the input's size, output position q reads input position q + delta,
/// with a fixed delta per kernel offset `k`. For output positions q0..q0+len: the input channel's range
/// `c0..c0 + (i1 - i0)` that corresponds to positions `q0 + i0..q0 + i1` (the rest falls before or after the
/// channel). Positions inside the range may still read the padding; [`zero_padding`] clears those.
pub(super) fn same_size_span(
    g: &ConvGeom,
    q0: usize,
    len: usize,
    k: [usize; 3],
) -> (usize, usize, usize) {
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
