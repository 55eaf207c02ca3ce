//! Broadcast convolutions (AVX-512): tiles of 12 output positions x 32 output channels, each position's input
//! broadcast from the phase-split input, for the forward, the strided dX and every weight gradient. Chosen
//! before the other paths where `policy` says.

use super::geom::ConvGeom;
use super::phases::Phases;
use super::policy::{
    broadcast_applies, pool_is_parallel, runs_broadcast, runs_broadcast_weight_gradient,
};
use crate::kernels::alloc::par_filled;
use crate::kernels::gemm::{ChannelPanels, broadcast_conv};
use crate::kernels::gemm::{RowEpilogue, as_f32, as_f32_mut, from_f32_vec};
use crate::kernels::tuning::BROADCAST_MAX_CHANNELS;
use crate::tensor::Float;

/// A convolution as a broadcast product ([`broadcast_conv`]): the input zero-padded and split into its
/// stride's phases ([`Phases`]) once, output position (oz, oy, ox) reading im2col row r at `rows[r] + (oz·Hq +
/// oy)·Wq + ox` of its item's phases. No column is computed and dropped, and no im2col row is made. The same
/// sums in the same order as im2col's packed GEMM. `weights` lays the weights (cout x kdim) out as panels, only
/// when the product runs. None unless T is f32 and [`runs_broadcast`].
pub(super) fn conv_broadcast<T: Float>(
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

/// The input gradient of a conv that is not same-size (the strided convs, and so the forward of a transposed
/// conv) as broadcast products ([`broadcast_conv`]), one per phase of the input, with no dcol buffer and no
/// col2im (docs/architecture.md "The packed GEMM", broadcast convolutions). Along an axis of stride s, input
/// position i (padded u = i + p = s·t + f) is reached only by the taps r = f + s·m, from output t - m:
/// dX[c, i] = Σ_o Σ_m w[o, c, f + s·m] · dY[o, t - m]. For each phase f the positions of that phase are the
/// tiles' positions (window origin t in dY zero-padded by `pad`), the rows (o, m) the reduction, the channels
/// c the vectors; the result is scattered to the phase's places in dX. None unless both channel counts are at
/// most [`BROADCAST_MAX_CHANNELS`] (cin the product's channels, cout·taps its reduction, over a dY that the
/// tiles reread, so wide convs reread it from L3), on the AVX-512 kernel, T is f32, and `broadcast_applies`.
pub(super) fn conv_backward_data_broadcast<T: Float>(
    dy: &[T],
    w: &[T],
    g: &ConvGeom,
) -> Option<Vec<T>> {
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

/// The weight gradient as a broadcast product ([`broadcast_conv`], docs/architecture.md "The packed GEMM",
/// broadcast convolutions) with the roles of positions and taps exchanged: dWᵀ's tile is 12 im2col rows
/// (taps) x 32 output channels, and the reduction runs over the output positions of all items. Step q (item
/// b, position o) broadcasts, for each tap r of the tile, the input `rows[r] + b·item + (oz·Hq + oy)·Wq + ox`
/// of the phases, and loads dY's 32 channels at q (dY repacked position-major once). Stored transposed, the
/// tile is 32 channel rows of 12 taps: dW itself. The sums run over the k blocks of positions at multiples of
/// KC, so the bits differ from the im2col path's (they do not depend on the thread count). None unless
/// [`runs_broadcast_weight_gradient`] and T is f32.
pub(super) fn conv_backward_weight_broadcast<T: Float>(
    x: &[T],
    dy: &[T],
    g: &ConvGeom,
) -> Option<Vec<T>> {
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
