//! Bilinear and trilinear sampling of feature maps at continuous points, with zero padding, and gradients to
//! both the map and the points. `grid_sample` wraps the bilinear kernel with PyTorch's normalised-coordinate
//! conventions (align_corners true and false).
//!
//! Coordinates are in pixel-index units: x indexes the last axis (W), y the one before (H), z the depth (D).
//! A point at x = 2.0 reads column 2 exactly. Each of the 2^d corners contributes only when it lies inside the
//! map (PyTorch's `padding_mode="zeros"`).

use rayon::prelude::*;

use crate::tensor::Float;

/// Interpolation stencil of one point, kept small (it is re-read once per channel): the offset of the lowest
/// corner (may lie outside), the fractional position per axis, and which of the 2^d corners are inside.
#[derive(Clone, Copy)]
pub struct Stencil<T> {
    base: isize,
    frac: [T; 3],
    valid: u8,
}

/// Per-axis element strides of a plane of spatial size `dims` (D?, H, W order), indexed by point axis
/// (x = 0 along W, y = 1, z = 2).
fn axis_strides(dims: &[usize]) -> [isize; 3] {
    let d = dims.len();
    let mut st = [0isize; 3];
    let mut acc = 1isize;
    for a in 0..d {
        st[a] = acc;
        acc *= dims[d - 1 - a] as isize;
    }
    st
}

/// Builds the stencil of a point `c` (x, y[, z]) over a plane of spatial size `dims` (D?, H, W order).
fn stencil<T: Float>(c: &[T], dims: &[usize], st: &[isize; 3]) -> Stencil<T> {
    let d = c.len();
    let mut base = 0isize;
    let mut frac = [T::zero(); 3];
    let mut lo = [0isize; 3];
    for a in 0..d {
        let f = c[a].floor();
        lo[a] = if f.is_finite() {
            f.as_f64().clamp(-1e9, 1e9) as isize
        } else {
            -1_000_000_000
        };
        frac[a] = if f.is_finite() { c[a] - f } else { T::zero() };
        base += lo[a] * st[a];
    }
    let mut valid = 0u8;
    for corner in 0..(1usize << d) {
        let inside = (0..d).all(|a| {
            let i = lo[a] + ((corner >> a) & 1) as isize;
            i >= 0 && i < dims[d - 1 - a] as isize
        });
        if inside {
            valid |= 1 << corner;
        }
    }
    Stencil { base, frac, valid }
}

/// Offset and weight of corner `k` of a stencil.
#[inline(always)]
fn corner<T: Float>(s: &Stencil<T>, k: usize, d: usize, st: &[isize; 3]) -> (usize, T) {
    let mut off = s.base;
    let mut w = T::one();
    for a in 0..d {
        if (k >> a) & 1 == 1 {
            off += st[a];
            w *= s.frac[a];
        } else {
            w *= T::one() - s.frac[a];
        }
    }
    (off as usize, w)
}

/// d(weight of corner k)/d(coordinate a).
#[inline(always)]
fn corner_dw<T: Float>(s: &Stencil<T>, k: usize, d: usize, a: usize) -> T {
    let mut p = if (k >> a) & 1 == 1 {
        T::one()
    } else {
        -T::one()
    };
    for b in 0..d {
        if b != a {
            p *= if (k >> b) & 1 == 1 {
                s.frac[b]
            } else {
                T::one() - s.frac[b]
            };
        }
    }
    p
}

/// The bilinear stencil of one point on an (h, w) channel-last plane, with every corner resolved: flat pixel
/// offsets, weights, and the weights' derivatives in x and y, for the fused multi-view kernels
/// (`kernels::fusion`). It is built from [`stencil`], so both kinds of sampling share one rule for
/// out-of-range and non-finite coordinates: a corner outside the plane, and every corner of a non-finite point,
/// contributes nothing.
#[derive(Clone, Copy)]
pub(crate) struct Corners<T> {
    pub off: [usize; 4],
    pub w: [T; 4],
    pub dwx: [T; 4],
    pub dwy: [T; 4],
    pub valid: u8,
}

/// [`Corners`] of the point (x, y) on an (h, w) plane.
pub(crate) fn corners<T: Float>(x: T, y: T, h: usize, w: usize) -> Corners<T> {
    let dims = [h, w];
    let st = axis_strides(&dims);
    let s = stencil(&[x, y], &dims, &st);
    let mut c = Corners {
        off: [0; 4],
        w: [T::zero(); 4],
        dwx: [T::zero(); 4],
        dwy: [T::zero(); 4],
        valid: s.valid,
    };
    for k in (0..4).filter(|k| s.valid >> k & 1 == 1) {
        (c.off[k], c.w[k]) = corner(&s, k, 2, &st);
        c.dwx[k] = corner_dw(&s, k, 2, 0);
        c.dwy[k] = corner_dw(&s, k, 2, 1);
    }
    c
}

/// Samples `map` (N, C, *dims) at `pts` (N, P, d) -> (N, C, P).
pub fn sample_forward<T: Float>(
    map: &[T],
    n: usize,
    c: usize,
    dims: &[usize],
    pts: &[T],
    p: usize,
) -> (Vec<T>, Vec<Stencil<T>>) {
    let d = dims.len();
    let plane: usize = dims.iter().product();
    let st = axis_strides(dims);
    let sts: Vec<Stencil<T>> = pts
        .par_chunks(d)
        .with_min_len(1024)
        .map(|q| stencil(q, dims, &st))
        .collect();
    let mut out = vec![T::zero(); n * c * p];
    out.par_chunks_mut(p).enumerate().for_each(|(nc, o)| {
        let b = nc / c;
        let m = &map[nc * plane..(nc + 1) * plane];
        for (j, o) in o.iter_mut().enumerate() {
            let s = &sts[b * p + j];
            let mut acc = T::zero();
            for k in 0..(1usize << d) {
                if s.valid >> k & 1 == 1 {
                    let (off, w) = corner(s, k, d, &st);
                    acc += w * m[off];
                }
            }
            *o = acc;
        }
    });
    (out, sts)
}

/// The map's gradient of [`sample_forward`]: the output gradient `gd` (N, C, P) spread to the stencils'
/// corners of a zero map of `numel` values.
pub fn sample_backward_map<T: Float>(
    gd: &[T],
    (numel, c, p): (usize, usize, usize),
    dims: &[usize],
    sts: &[Stencil<T>],
) -> Vec<T> {
    let d = dims.len();
    let plane: usize = dims.iter().product();
    let st = axis_strides(dims);
    let corners = 1usize << d;
    let mut gm = vec![T::zero(); numel];
    gm.par_chunks_mut(plane).enumerate().for_each(|(nc, gmp)| {
        let b = nc / c;
        let gr = &gd[nc * p..(nc + 1) * p];
        for (j, &gv) in gr.iter().enumerate() {
            let s = &sts[b * p + j];
            for k in 0..corners {
                if s.valid >> k & 1 == 1 {
                    let (off, w) = corner(s, k, d, &st);
                    gmp[off] += w * gv;
                }
            }
        }
    });
    gm
}

/// The points' gradient of [`sample_forward`]: d(out)/d(point) of every stencil, contracted with `gd`
/// (N, C, P) over the channels of `md` (the map).
pub fn sample_backward_points<T: Float>(
    gd: &[T],
    md: &[T],
    (c, p): (usize, usize),
    dims: &[usize],
    sts: &[Stencil<T>],
) -> Vec<T> {
    let d = dims.len();
    let plane: usize = dims.iter().product();
    let st = axis_strides(dims);
    let corners = 1usize << d;
    let mut gp = vec![T::zero(); sts.len() * d];
    gp.par_chunks_mut(d)
        .with_min_len(256)
        .enumerate()
        .for_each(|(bj, gq)| {
            let (b, j) = (bj / p, bj % p);
            let s = &sts[bj];
            let offs: Vec<(usize, usize)> = (0..corners)
                .filter(|k| s.valid >> k & 1 == 1)
                .map(|k| (k, corner(s, k, d, &st).0))
                .collect();
            let dws: Vec<[T; 3]> = offs
                .iter()
                .map(|&(k, _)| {
                    [0, 1, 2].map(|a| {
                        if a < d {
                            corner_dw(s, k, d, a)
                        } else {
                            T::zero()
                        }
                    })
                })
                .collect();
            for ch in 0..c {
                let gv = gd[(b * c + ch) * p + j];
                if gv == T::zero() {
                    continue;
                }
                let mp = &md[(b * c + ch) * plane..(b * c + ch + 1) * plane];
                for (&(_, off), dw) in offs.iter().zip(&dws) {
                    let v = mp[off] * gv;
                    for a in 0..d {
                        gq[a] += dw[a] * v;
                    }
                }
            }
        });
    gp
}
