//! Convolutions whose windows do not overlap (kernel = stride, no padding) as a pointwise conv of their
//! patches.

use super::geom::ConvGeom;
use crate::kernels::alloc::par_filled;
use crate::tensor::Float;

/// The patches of a conv whose windows do not overlap ([`ConvGeom::patchwise`]): x (n, cin, p_in) as (n,
/// cin·kk, p_out), row c·kk + r holding tap r of every output's window in channel c (im2col's matrix, each
/// input element at most once; for a strided 1x1 conv, the input at the output positions).
pub(super) fn patches<T: Float>(x: &[T], g: &ConvGeom) -> Vec<T> {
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
pub(super) fn unpatch<T: Float>(xs: &[T], g: &ConvGeom) -> Vec<T> {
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
