//! The broadcast product that convolutions run on AVX-512 (`kernels::conv`'s broadcast path): weights packed
//! per 32 output channels ([`ChannelPanels`]), tiles of 12 positions x 32 channels, each position's inputs
//! broadcast from the phase-split input, tasks of whole tiles shared evenly over the threads.

#[cfg(target_arch = "x86_64")]
use super::avx512;
use super::driver::{Epilogue, SharedC};
use super::kernel::{KC, Kernel};
use super::microkernel::{BC, BR, BroadcastTile};
use crate::kernels::alloc::par_filled;
use rayon::prelude::*;

/// Most (tile, panel) pairs one task of the broadcast product covers (their running sums: 1.5 KB each).
const BROADCAST_TASK_TILES: usize = 64;

/// A (m x k) as the broadcast product's right operand ([`broadcast_conv`]): panels of [`BC`] rows, each stored
/// k-major (`[panel][k][BC]`, row j of a panel at lane j), zero past row m.
pub struct ChannelPanels {
    pub(super) m: usize,
    pub(super) k: usize,
    pub(super) data: Vec<f32>,
}

impl ChannelPanels {
    /// The panels of the m x (items·p) matrix whose column `b·p + o` is position o of item b in `a` (items, m,
    /// p): element (i, b·p + o) is `a[(b·m + i)·p + o]` (a conv's output gradient, position-major). Blocks of
    /// 16 channels x 16 positions go through a register transpose; the rest one by one.
    pub fn from_items(a: &[f32], items: usize, m: usize, p: usize) -> Self {
        assert_eq!(
            a.len(),
            items * m * p,
            "channel panels: a is not items x m x p"
        );
        let k = items * p;
        let simd = cfg!(target_arch = "x86_64") && Kernel::Avx512.is_supported();
        // each panel zeroed (the rows past m) and filled by one task
        let data = par_filled(m.div_ceil(BC) * k * BC, k * BC, |q, panel: &mut [f32]| {
            for b in 0..items {
                let dst = &mut panel[b * p * BC..(b + 1) * p * BC];
                for half in 0..2 {
                    let c0 = q * BC + 16 * half;
                    let nch = 16.min(m.saturating_sub(c0));
                    let row = |j: usize| &a[(b * m + c0 + j) * p..(b * m + c0 + j + 1) * p];
                    let whole = if simd && nch == 16 { p / 16 * 16 } else { 0 };
                    for o0 in (0..whole).step_by(16) {
                        let src: [*const f32; 16] =
                            std::array::from_fn(|j| row(j)[o0..o0 + 16].as_ptr());
                        let out =
                            dst[o0 * BC + 16 * half..(o0 + 15) * BC + 16 * half + 16].as_mut_ptr();
                        // SAFETY: each source row is a 16-float slice of a, and destination row r is
                        // floats (o0 + r)·BC + 16·half .. + 16 of this panel's item block, inside the slice
                        // `out` starts (row 15 ends at its end); a and the panels do not overlap. AVX-512F
                        // was checked.
                        #[cfg(target_arch = "x86_64")]
                        unsafe {
                            avx512::transpose16_rows(&src, out, BC)
                        };
                        #[cfg(not(target_arch = "x86_64"))]
                        let _ = (src, out);
                    }
                    for j in 0..nch {
                        for (o, &v) in row(j).iter().enumerate().skip(whole) {
                            dst[o * BC + 16 * half + j] = v;
                        }
                    }
                }
            }
        });
        ChannelPanels { m, k, data }
    }

    /// The panels of a same-size conv's adjoint weights, straight from the conv's weights `w` (cout x cin x
    /// kk): the cin x cout·kk matrix with element (c, o·kk + r) = `w[o][c][kk - 1 - r]` (as
    /// [`PackedA::flipped_transposed`]). Each panel reads, for each o, its 32 input channels' kk taps as one
    /// contiguous block of w, and writes them as one contiguous block of the panel (an element-by-element walk
    /// would read w at a stride).
    pub fn flipped(w: &[f32], cout: usize, cin: usize, kk: usize) -> Self {
        assert_eq!(w.len(), cout * cin * kk, "channel panels: conv weight size");
        let k = cout * kk;
        // each panel zeroed (the rows past m) and filled by one task
        let data = par_filled(cin.div_ceil(BC) * k * BC, k * BC, |q, panel: &mut [f32]| {
            let (c0, nch) = (q * BC, BC.min(cin - q * BC));
            for (o, dst) in panel.chunks_exact_mut(kk * BC).enumerate() {
                let src = &w[(o * cin + c0) * kk..][..nch * kk];
                for (j, taps) in src.chunks_exact(kk).enumerate() {
                    for (r, &v) in taps.iter().enumerate() {
                        dst[(kk - 1 - r) * BC + j] = v;
                    }
                }
            }
        });
        ChannelPanels { m: cin, k, data }
    }

    /// The panels of the m x k matrix whose element (i, p) is `a(i, p)`.
    pub fn from_fn(m: usize, k: usize, a: impl Fn(usize, usize) -> f32 + Sync) -> Self {
        // each panel zeroed (the rows past m) and filled by one task
        let data = par_filled(m.div_ceil(BC) * k * BC, k * BC, |q, panel: &mut [f32]| {
            for (p, lanes) in panel.chunks_exact_mut(BC).enumerate() {
                for (j, v) in lanes.iter_mut().enumerate().take(m.saturating_sub(q * BC)) {
                    *v = a(q * BC + j, p);
                }
            }
        });
        ChannelPanels { m, k, data }
    }
}

/// A convolution as `Y_b = W · col(x_b)` computed with the roles of the tile turned (docs/architecture.md "The
/// packed GEMM", broadcast convolutions): each tile is [`BR`] output positions x [`BC`] output channels, the
/// positions' inputs are broadcast straight from `x` and the weights are the vectors. Output position o of
/// item b reads, at k step p, `x[b·item + pos[o] + rows[p]]`, so no im2col row is made and no B is packed; the
/// positions of a tile need not be contiguous in x (they cross output rows and strides freely). y is (items, m,
/// P = pos.len()), each tile stored transposed into its channels' rows, then `epi` per channel.
///
/// Bits: every element is `((S_0 + S_1) + …)` over the k blocks at multiples of [`KC`], each summed by FMA in
/// increasing p from zero, then the epilogue: the sums and order of the packed GEMM of W with the im2col
/// matrix, independent of the thread count.
///
/// The output is a new vector of `items` items, not zeroed first: the tiles and their panels write every (item,
/// channel, position) of it exactly once.
#[allow(clippy::too_many_arguments)]
pub fn broadcast_conv(
    w: &ChannelPanels,
    x: &[f32],
    item: usize,
    rows: &[usize],
    pos: &[usize],
    items: usize,
    epi: Epilogue,
    parallel: bool,
) -> Vec<f32> {
    let n = items * w.m * pos.len();
    let mut y = Vec::with_capacity(n);
    // SAFETY: y has capacity for n = items·m·P floats. After the call every one of them is written: the tasks
    // cover all items x tiles, each tile's positions t0 .. t0 + h cover 0..P, and for each tile every panel
    // stores its nch channels (all m); a panic unwinds with y's length still 0.
    unsafe {
        broadcast_conv_raw(w, x, item, rows, pos, y.as_mut_ptr(), items, epi, parallel);
        y.set_len(n);
    }
    y
}

/// The body of [`broadcast_conv`]: writes the items·m·P floats at `y`.
///
/// # Safety
/// `y` is valid for writes of `items · m · P` floats, and nothing else accesses them during the call.
#[allow(clippy::too_many_arguments)]
unsafe fn broadcast_conv_raw(
    w: &ChannelPanels,
    x: &[f32],
    item: usize,
    rows: &[usize],
    pos: &[usize],
    y: *mut f32,
    items: usize,
    epi: Epilogue,
    parallel: bool,
) {
    let (m, k, p) = (w.m, w.k, pos.len());
    assert!(
        Kernel::Avx512.is_supported(),
        "broadcast conv: AVX-512 not supported by this CPU"
    );
    assert_eq!(
        rows.len(),
        k,
        "broadcast conv: {} rows for k = {k}",
        rows.len()
    );
    if m == 0 || p == 0 || items == 0 {
        return;
    }
    let reach =
        (items - 1) * item + rows.iter().max().unwrap_or(&0) + pos.iter().max().unwrap_or(&0);
    assert!(
        k == 0 || reach < x.len(),
        "broadcast conv: x is read past its end"
    );
    if let Some(bias) = epi.bias {
        assert_eq!(bias.len(), m, "broadcast conv: bias length");
    }
    let tiles = p.div_ceil(BR);
    let total = items * tiles;
    let threads = if parallel {
        rayon::current_num_threads()
    } else {
        1
    };
    // a task is a range of consecutive tiles under every panel of channels (their running sums ≤ 96 KB), k
    // block by k block: the range's inputs for one k block are read from L1/L2 by all panels, each panel's
    // block (32 KB) by all tiles
    let panels = m.div_ceil(BC);
    let per_task = balanced_task_size(total, (BROADCAST_TASK_TILES / panels).max(1), threads);
    let yc = SharedC(y);
    let run = |range: usize| {
        let qs = 0..panels;
        let first = range * per_task;
        let count = per_task.min(total - first);
        // tile u of the task: item, first position, height, and where its positions' inputs are
        let place = |u: usize| {
            let t = first + u;
            let (b, t0) = (t / tiles, (t % tiles) * BR);
            let h = BR.min(p - t0);
            let xb = &x[b * item..];
            let px: [*const f32; BR] =
                std::array::from_fn(|i| xb[pos[t0 + i.min(h - 1)]..].as_ptr());
            (b, t0, h, px)
        };
        let places: Vec<_> = (0..count).map(place).collect();
        // the running sums of the task's (panel, tile) pairs, not zeroed first: the first k block stores the
        // first h rows of each whole (`load` false), and only those rows are read, by later blocks and the
        // store. With k = 0 there is no k block, and the sums are zeros.
        let len = qs.len() * count * BR * BC;
        let mut acc = Box::<[f32]>::new_uninit_slice(len);
        if k == 0 {
            acc.iter_mut().for_each(|v| _ = v.write(0.0));
        }
        // one k block (≤ 32 KB of each panel) at a time, under every tile of the task
        for pc in (0..k).step_by(KC) {
            let kc = KC.min(k - pc);
            for (qi, q) in qs.clone().enumerate() {
                let panel = &w.data[q * k * BC..(q + 1) * k * BC];
                for (u, &(_, _, h, px)) in places.iter().enumerate() {
                    let tile = BroadcastTile {
                        kc,
                        px,
                        rows: rows[pc..pc + kc].as_ptr(),
                        w: panel[pc * BC..(pc + kc) * BC].as_ptr(),
                        acc: acc[(qi * count + u) * BR * BC..].as_mut_ptr().cast(),
                        load: pc > 0,
                    };
                    // SAFETY: the tile satisfies BroadcastTile's contract for h rows: px[i] + rows[p] is
                    // inside x (checked above: reach < x.len()), w has kc·BC floats, acc BR·BC; AVX-512 is
                    // supported.
                    unsafe { run_broadcast(&tile, h) };
                }
            }
        }
        for (qi, q) in qs.enumerate() {
            let nch = BC.min(m - q * BC);
            let mut bias = [0.0f32; BC];
            if let Some(b) = epi.bias {
                bias[..nch].copy_from_slice(&b[q * BC..q * BC + nch]);
            }
            for (u, &(b, t0, h, _)) in places.iter().enumerate() {
                let out = (b * m + q * BC) * p + t0;
                // SAFETY: channel rows q·BC.. + nch of item b, columns t0..t0 + h, lie inside y
                // (items·m·P floats); this task is the only writer of its tiles' columns (tiles are disjoint
                // position ranges). The store reads the pair's first h rows of sums, written by the first k
                // block (or zeroed when k = 0).
                unsafe {
                    avx512::store_broadcast_tile(
                        acc[(qi * count + u) * BR * BC..].as_ptr().cast(),
                        h,
                        bias.as_ptr(),
                        epi.bias.is_some(),
                        epi.relu,
                        yc.at(out),
                        p,
                        nch,
                    )
                };
            }
        }
    };
    let tasks = total.div_ceil(per_task);
    if threads > 1 {
        (0..tasks).into_par_iter().for_each(run);
    } else {
        (0..tasks).for_each(run);
    }
}

/// Tiles per task when `total` tiles are split into tasks of at most `cap`, on `threads` threads: as many
/// tasks as the cap asks for, rounded up to a multiple of the threads, and the tiles shared evenly among them.
/// (With 144 tiles of at most 32 — the neck's 64-channel weight gradient — five tasks kept one thread busy
/// for three while the other ran two.) Each tile's whole sum runs inside one task, so how the tiles are
/// grouped never changes a bit and may follow the thread count. `gemm_prepacked` rounds its column chunks up to
/// a multiple of the threads for the same reason; it splits NR-wide panels, not tiles, and only when there are
/// more chunks than threads, so the two rules stay apart.
fn balanced_task_size(total: usize, cap: usize, threads: usize) -> usize {
    let tasks = total.div_ceil(cap).next_multiple_of(threads.max(1));
    total.div_ceil(tasks).clamp(1, cap)
}

/// Runs the broadcast kernel for tile height h.
///
/// # Safety
/// `t` satisfies [`BroadcastTile`]'s contract for h rows (1 ≤ h ≤ BR) and the CPU supports AVX-512F.
unsafe fn run_broadcast(t: &BroadcastTile, h: usize) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: forwarded from this function's contract.
    unsafe {
        use super::avx512::broadcast_avx512 as k;
        match h {
            12 => k::<12>(t),
            11 => k::<11>(t),
            10 => k::<10>(t),
            9 => k::<9>(t),
            8 => k::<8>(t),
            7 => k::<7>(t),
            6 => k::<6>(t),
            5 => k::<5>(t),
            4 => k::<4>(t),
            3 => k::<3>(t),
            2 => k::<2>(t),
            1 => k::<1>(t),
            _ => unreachable!("broadcast tile height {h}"),
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (t, h);
        unreachable!("no broadcast kernel on this architecture")
    }
}

#[cfg(test)]
mod tests {
    use super::balanced_task_size;

    /// Tasks of at most the cap cover every tile and come in a multiple of the threads where the tiles
    /// divide evenly: the neck's 64-channel weight gradient (144 tiles of at most 32) makes six tasks of 24 on
    /// two threads, not five of 32; 17 tiles of at most 4 make six tasks, not five.
    #[test]
    fn broadcast_tasks_are_shared_evenly() {
        let tasks = |total: usize, cap: usize, threads: usize| {
            total.div_ceil(balanced_task_size(total, cap, threads))
        };
        assert_eq!(balanced_task_size(144, 32, 2), 24);
        assert_eq!(tasks(144, 32, 2), 6);
        assert_eq!(tasks(17, 4, 2), 6);
        assert_eq!(tasks(5, 32, 2), 2);
        assert_eq!(tasks(2134, 32, 2), 67);
        for total in 1..400 {
            for cap in [1, 2, 5, 16, 32, 64] {
                for threads in [1, 2, 3, 8] {
                    let per = balanced_task_size(total, cap, threads);
                    assert!((1..=cap).contains(&per), "{total} {cap} {threads}: {per}");
                    assert!(tasks(total, cap, threads) >= total.div_ceil(cap));
                    assert_eq!(
                        balanced_task_size(total, cap, 1),
                        total.div_ceil(total.div_ceil(cap))
                    );
                }
            }
        }
    }
}
