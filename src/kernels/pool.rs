//! Max pooling (2D; the ResNet stem's 3x3 / stride 2 / padding 1) and resizing: nearest upsampling to a given
//! size (FPN top-down path) and trilinear resize with align_corners=False (forward only, the head's valid mask).
//! Raw (N·C planes, row-major) forward and backward loops; the graph ops are in `ops::pool`.

use rayon::prelude::*;

use crate::tensor::Float;

/// Output size of a pooling window `k` with `stride` and `pad` over `size` (floor mode).
pub fn pooled_size(size: usize, k: usize, stride: usize, pad: usize) -> usize {
    (size + 2 * pad - k) / stride + 1
}

/// `max_pool2d` over `planes` planes of h x w (floor mode, padding never wins, a NaN in the window gives NaN):
/// the maxima, and with `keep_arg` each maximum's offset in its input plane (the first maximum, or NaN, in
/// window scan order) for [`max_pool2d_backward`].
pub fn max_pool2d_forward<T: Float>(
    x: &[T],
    planes: usize,
    (h, w): (usize, usize),
    (k, stride, pad): (usize, usize, usize),
    keep_arg: bool,
) -> (Vec<T>, Vec<u32>) {
    let ho = pooled_size(h, k, stride, pad);
    let wo = pooled_size(w, k, stride, pad);
    let mut out = vec![T::zero(); planes * ho * wo];
    // the window maxima's input offsets, kept only for a backward pass
    let mut arg = vec![0u32; if keep_arg { planes * ho * wo } else { 0 }];
    // each output's window clipped to the input once per row and column: taps lo..hi of k
    let taps = |o: usize, size: usize| {
        let start = (o * stride) as isize - pad as isize;
        let lo = (-start).clamp(0, k as isize) as usize;
        let hi = (size as isize - start).clamp(0, k as isize) as usize;
        (start, lo, hi.max(lo))
    };
    let cols: Vec<(isize, usize, usize)> = (0..wo).map(|ox| taps(ox, w)).collect();
    // the window in scan order, padding skipped (padding never wins): a later tap replaces the best only
    // when it is larger, or NaN while the best is not, so the result is the first maximum, and the first
    // NaN wins
    let update = |best: &mut T, bi: &mut u32, v: T, i: usize| {
        let take = (v > *best) | (v.is_nan() & !best.is_nan());
        *best = if take { v } else { *best };
        *bi = if take { i as u32 } else { *bi };
    };
    let plane = |pl: usize, o: &mut [T], mut a: Option<&mut [u32]>| {
        let xp = &x[pl * h * w..(pl + 1) * h * w];
        let mut cmax = vec![T::zero(); w];
        for (oy, orow) in o.chunks_exact_mut(wo).enumerate() {
            let (y0, ky0, ky1) = taps(oy, h);
            let row = |ky: usize| (y0 + ky as isize) as usize * w;
            // output ox's window, clipped at the input's edges, in scan order
            let window = |ox: usize| {
                let (x0, kx0, kx1) = cols[ox];
                let at = move |ky: usize, kx: usize| row(ky) + (x0 + kx as isize) as usize;
                let (mut best, mut bi) = (xp[at(ky0, kx0)], at(ky0, kx0) as u32);
                for ky in ky0..ky1 {
                    for kx in kx0..kx1 {
                        update(&mut best, &mut bi, xp[at(ky, kx)], at(ky, kx));
                    }
                }
                (best, bi)
            };
            if let Some(a) = a.as_deref_mut() {
                // with the maxima's offsets for the backward pass: window by window
                for ox in 0..wo {
                    (orow[ox], a[oy * wo + ox]) = window(ox);
                }
                continue;
            }
            // values only: separably, the window's rows first (a running maximum across whole input rows,
            // which vectorises), then its columns from that row, rather than a running maximum tap by tap
            // across each output row. The maximum takes a NaN whenever it meets one, so a window with a NaN
            // gives NaN.
            let rows = &mut cmax;
            rows.copy_from_slice(&xp[row(ky0)..row(ky0) + w]);
            for ky in ky0 + 1..ky1 {
                for (b, &v) in rows.iter_mut().zip(&xp[row(ky)..row(ky) + w]) {
                    *b = nan_max(*b, v);
                }
            }
            for (o, &(x0, kx0, kx1)) in orow.iter_mut().zip(&cols) {
                let at = |kx: usize| rows[(x0 + kx as isize) as usize];
                *o = (kx0 + 1..kx1).fold(at(kx0), |b, kx| nan_max(b, at(kx)));
            }
        }
    };
    if arg.is_empty() {
        out.par_chunks_mut(ho * wo)
            .enumerate()
            .for_each(|(pl, o)| plane(pl, o, None));
    } else {
        out.par_chunks_mut(ho * wo)
            .zip(arg.par_chunks_mut(ho * wo))
            .enumerate()
            .for_each(|(pl, (o, a))| plane(pl, o, Some(a)));
    }
    (out, arg)
}

/// The gradient of [`max_pool2d_forward`]: each output's gradient `g` (planes x ho x wo) added at its maximum's
/// offset `arg` in a zero plane of `hw` = h·w values.
pub fn max_pool2d_backward<T: Float>(g: &[T], arg: &[u32], planes: usize, hw: usize) -> Vec<T> {
    let per = g.len() / planes.max(1);
    let mut gx = vec![T::zero(); planes * hw];
    gx.par_chunks_mut(hw).enumerate().for_each(|(pl, gp)| {
        for j in 0..per {
            gp[arg[pl * per + j] as usize] += g[pl * per + j];
        }
    });
    gx
}

/// The source rows and columns of a nearest resize of h x w to oh x ow (PyTorch's `mode="nearest"`).
pub fn nearest_taps(h: usize, w: usize, oh: usize, ow: usize) -> (Vec<usize>, Vec<usize>) {
    (
        (0..oh).map(|i| nearest_src(i, h, oh)).collect(),
        (0..ow).map(|i| nearest_src(i, w, ow)).collect(),
    )
}

/// Nearest resize of `planes` planes of h x w (`w` = the input width) to the taps' size.
pub fn upsample_nearest2d_forward<T: Float>(
    x: &[T],
    planes: usize,
    (h, w): (usize, usize),
    (sy, sx): (&[usize], &[usize]),
) -> Vec<T> {
    let (oh, ow) = (sy.len(), sx.len());
    let mut out = vec![T::zero(); planes * oh * ow];
    out.par_chunks_mut(oh * ow).enumerate().for_each(|(pl, o)| {
        let xp = &x[pl * h * w..];
        for (y, &iy) in sy.iter().enumerate() {
            for (xx, &ix) in sx.iter().enumerate() {
                o[y * ow + xx] = xp[iy * w + ix];
            }
        }
    });
    out
}

/// The gradient of [`upsample_nearest2d_forward`]: each copy's gradient summed into its source.
pub fn upsample_nearest2d_backward<T: Float>(
    g: &[T],
    planes: usize,
    (h, w): (usize, usize),
    (sy, sx): (&[usize], &[usize]),
) -> Vec<T> {
    let (oh, ow) = (sy.len(), sx.len());
    let mut gx = vec![T::zero(); planes * h * w];
    gx.par_chunks_mut(h * w).enumerate().for_each(|(pl, gp)| {
        let gpl = &g[pl * oh * ow..(pl + 1) * oh * ow];
        for (y, &iy) in sy.iter().enumerate() {
            for (xx, &ix) in sx.iter().enumerate() {
                gp[iy * w + ix] += gpl[y * ow + xx];
            }
        }
    });
    gx
}

/// Trilinear resize of `planes` volumes of `ins` to `size` with `align_corners=False`:
/// src = max(0, (dst + 0.5) · in/out - 0.5).
pub fn resize_trilinear_forward<T: Float>(
    x: &[T],
    planes: usize,
    ins: [usize; 3],
    size: [usize; 3],
) -> Vec<T> {
    let taps: Vec<Vec<(usize, usize, T)>> = (0..3)
        .map(|a| {
            (0..size[a])
                .map(|o| linear_src(o, ins[a], size[a]))
                .collect()
        })
        .collect();
    let plane_in = ins[0] * ins[1] * ins[2];
    let plane_out = size[0] * size[1] * size[2];
    let mut out = vec![T::zero(); planes * plane_out];
    out.par_chunks_mut(plane_out)
        .enumerate()
        .for_each(|(pl, o)| {
            let xp = &x[pl * plane_in..(pl + 1) * plane_in];
            let at = |z: usize, y: usize, xx: usize| xp[(z * ins[1] + y) * ins[2] + xx];
            for (oz, &(z0, z1, lz)) in taps[0].iter().enumerate() {
                for (oy, &(y0, y1, ly)) in taps[1].iter().enumerate() {
                    for (ox, &(x0, x1, lx)) in taps[2].iter().enumerate() {
                        let one = T::one();
                        let v = (one - lz)
                            * ((one - ly) * ((one - lx) * at(z0, y0, x0) + lx * at(z0, y0, x1))
                                + ly * ((one - lx) * at(z0, y1, x0) + lx * at(z0, y1, x1)))
                            + lz * ((one - ly)
                                * ((one - lx) * at(z1, y0, x0) + lx * at(z1, y0, x1))
                                + ly * ((one - lx) * at(z1, y1, x0) + lx * at(z1, y1, x1)));
                        o[(oz * size[1] + oy) * size[2] + ox] = v;
                    }
                }
            }
        });
    out
}

/// PyTorch's nearest source index: floor(dst · (in / out)) computed in f32, clamped to in - 1.
fn nearest_src(dst: usize, inp: usize, out: usize) -> usize {
    let scale = inp as f32 / out as f32;
    ((dst as f32 * scale).floor() as usize).min(inp - 1)
}

/// PyTorch's linear source taps for align_corners=False: (i0, i1, weight of i1).
fn linear_src<T: Float>(dst: usize, inp: usize, out: usize) -> (usize, usize, T) {
    let scale = inp as f64 / out as f64;
    let src = ((dst as f64 + 0.5) * scale - 0.5).max(0.0);
    let i0 = (src.floor() as usize).min(inp - 1);
    let i1 = if i0 + 1 < inp { i0 + 1 } else { i0 };
    (i0, i1, T::from_f64(src - i0 as f64))
}

/// The larger of a running maximum b and v, or v if it is NaN (so a NaN, once met, stays).
fn nan_max<T: Float>(b: T, v: T) -> T {
    if v > b || v.is_nan() { v } else { b }
}
