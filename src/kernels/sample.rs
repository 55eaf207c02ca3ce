//! Bilinear and trilinear sampling of feature maps at continuous points, with zero padding, and gradients to
//! both the map and the points. `grid_sample` wraps the bilinear kernel with PyTorch's normalised-coordinate
//! conventions (align_corners true and false).
//!
//! Coordinates are in pixel-index units: x indexes the last axis (W), y the one before (H), z the depth (D).
//! A point at x = 2.0 reads column 2 exactly. Each of the 2^d corners contributes only when it lies inside the
//! map (PyTorch's `padding_mode="zeros"`).

use rayon::prelude::*;

use crate::tensor::{Float, Tensor};

/// Interpolation stencil of one point: up to 8 corners with offsets into a channel plane, weights, and the
/// derivative of each weight with respect to each coordinate.
#[derive(Clone, Copy)]
struct Stencil<T> {
    off: [usize; 8],
    w: [T; 8],
    dw: [[T; 3]; 8],
    valid: u8, // bit per corner
}

/// Builds the stencil of a point `c` (x, y[, z]) over a plane of spatial size `dims` (D?, H, W order).
fn stencil<T: Float>(c: &[T], dims: &[usize]) -> Stencil<T> {
    let d = c.len();
    let mut st = Stencil {
        off: [0; 8],
        w: [T::zero(); 8],
        dw: [[T::zero(); 3]; 8],
        valid: 0,
    };
    // axis a of the point (x=0, y=1, z=2) indexes spatial dim dims[d-1-a]
    let mut base = [0isize; 3];
    let mut frac = [T::zero(); 3];
    for a in 0..d {
        let f = c[a].floor();
        base[a] = if f.is_finite() {
            f.as_f64().clamp(-1e9, 1e9) as isize
        } else {
            -1_000_000_000
        };
        frac[a] = if f.is_finite() { c[a] - f } else { T::zero() };
    }
    for corner in 0..(1usize << d) {
        let mut w = T::one();
        let mut inside = true;
        let mut off = 0usize;
        let mut stride = 1usize;
        let mut fac = [T::zero(); 3];
        for a in 0..d {
            let bit = (corner >> a) & 1;
            let idx = base[a] + bit as isize;
            let size = dims[d - 1 - a];
            if idx < 0 || idx >= size as isize {
                inside = false;
            } else {
                off += idx as usize * stride;
            }
            stride *= size;
            fac[a] = if bit == 1 {
                frac[a]
            } else {
                T::one() - frac[a]
            };
            w *= fac[a];
        }
        if !inside {
            continue;
        }
        st.valid |= 1 << corner;
        st.off[corner] = off;
        st.w[corner] = w;
        for a in 0..d {
            let sign = if (corner >> a) & 1 == 1 {
                T::one()
            } else {
                -T::one()
            };
            let mut p = sign;
            for b in 0..d {
                if b != a {
                    p *= fac[b];
                }
            }
            st.dw[corner][a] = p;
        }
    }
    st
}

/// Samples `map` (N, C, *dims) at `pts` (N, P, d) -> (N, C, P).
fn sample_forward<T: Float>(
    map: &[T],
    n: usize,
    c: usize,
    dims: &[usize],
    pts: &[T],
    p: usize,
) -> (Vec<T>, Vec<Stencil<T>>) {
    let d = dims.len();
    let plane: usize = dims.iter().product();
    let st: Vec<Stencil<T>> = pts
        .par_chunks(d)
        .with_min_len(1024)
        .map(|q| stencil(q, dims))
        .collect();
    let mut out = vec![T::zero(); n * c * p];
    out.par_chunks_mut(p).enumerate().for_each(|(nc, o)| {
        let b = nc / c;
        let m = &map[nc * plane..(nc + 1) * plane];
        for (j, o) in o.iter_mut().enumerate() {
            let s = &st[b * p + j];
            let mut acc = T::zero();
            for k in 0..(1usize << d) {
                if s.valid >> k & 1 == 1 {
                    acc += s.w[k] * m[s.off[k]];
                }
            }
            *o = acc;
        }
    });
    (out, st)
}

fn sample_op<T: Float>(
    map: &Tensor<T>,
    pts: &Tensor<T>,
    d: usize,
    name: &'static str,
) -> Tensor<T> {
    assert_eq!(
        map.rank(),
        d + 2,
        "{name}: map must be (N, C, {d} spatial dims), got {:?}",
        map.shape()
    );
    assert!(
        pts.rank() == 3 && pts.dim(2) == d,
        "{name}: points must be (N, P, {d}), got {:?}",
        pts.shape()
    );
    let (n, c) = (map.dim(0), map.dim(1));
    assert_eq!(
        pts.dim(0),
        n,
        "{name}: batch sizes of map and points differ"
    );
    let p = pts.dim(1);
    let dims = map.shape()[2..].to_vec();
    let (out, st) = sample_forward(map.data(), n, c, &dims, pts.data(), p);
    let (m, pt) = (map.clone(), pts.clone());
    Tensor::from_op(
        out,
        vec![n, c, p],
        name,
        vec![map.clone(), pts.clone()],
        move |g, needs| {
            let plane: usize = dims.iter().product();
            let corners = 1usize << d;
            let gd = g.data();
            let gmap = needs[0].then(|| {
                let mut gm = vec![T::zero(); m.numel()];
                gm.par_chunks_mut(plane).enumerate().for_each(|(nc, gmp)| {
                    let b = nc / c;
                    let gr = &gd[nc * p..(nc + 1) * p];
                    for (j, &gv) in gr.iter().enumerate() {
                        let s = &st[b * p + j];
                        for k in 0..corners {
                            if s.valid >> k & 1 == 1 {
                                gmp[s.off[k]] += s.w[k] * gv;
                            }
                        }
                    }
                });
                Tensor::from_vec(gm, m.shape())
            });
            let gpts = needs[1].then(|| {
                let md = m.data();
                let mut gp = vec![T::zero(); pt.numel()];
                gp.par_chunks_mut(d).enumerate().for_each(|(bj, gq)| {
                    let (b, j) = (bj / p, bj % p);
                    let s = &st[bj];
                    for ch in 0..c {
                        let gv = gd[(b * c + ch) * p + j];
                        if gv == T::zero() {
                            continue;
                        }
                        let mp = &md[(b * c + ch) * plane..(b * c + ch + 1) * plane];
                        for k in 0..corners {
                            if s.valid >> k & 1 == 1 {
                                let v = mp[s.off[k]] * gv;
                                for a in 0..d {
                                    gq[a] += s.dw[k][a] * v;
                                }
                            }
                        }
                    }
                });
                Tensor::from_vec(gp, pt.shape())
            });
            vec![gmap, gpts]
        },
    )
}

impl<T: Float> Tensor<T> {
    /// Bilinear sampling of `self` (N, C, H, W) at pixel-index points `pts` (N, P, 2) given as (x, y), with zero
    /// padding -> (N, C, P). Differentiable in the map and the points. Same values as `grid_sample` with
    /// `align_corners=True` after mapping x = (gx + 1)/2 · (W - 1).
    pub fn bilinear_sample(&self, pts: &Tensor<T>) -> Tensor<T> {
        sample_op(self, pts, 2, "bilinear_sample")
    }

    /// Trilinear sampling of `self` (N, C, D, H, W) at index points `pts` (N, P, 3) given as (x, y, z) (x along
    /// W, z along D), with zero padding -> (N, C, P). Differentiable in the grid and the points.
    pub fn trilinear_sample(&self, pts: &Tensor<T>) -> Tensor<T> {
        sample_op(self, pts, 3, "trilinear_sample")
    }

    /// PyTorch `grid_sample(input, grid, mode="bilinear", padding_mode="zeros", align_corners)` for
    /// input (N, C, H, W) and grid (N, Ho, Wo, 2) in normalised [-1, 1] coordinates -> (N, C, Ho, Wo).
    pub fn grid_sample(&self, grid: &Tensor<T>, align_corners: bool) -> Tensor<T> {
        assert!(
            grid.rank() == 4 && grid.dim(3) == 2,
            "grid_sample: grid must be (N, Ho, Wo, 2)"
        );
        let (h, w) = (self.dim(2) as f64, self.dim(3) as f64);
        // x = a_x gx + b_x, y = a_y gy + b_y
        let (ax, bx, ay, by) = if align_corners {
            (
                (w - 1.0) / 2.0,
                (w - 1.0) / 2.0,
                (h - 1.0) / 2.0,
                (h - 1.0) / 2.0,
            )
        } else {
            (w / 2.0, (w - 1.0) / 2.0, h / 2.0, (h - 1.0) / 2.0)
        };
        let scale = Tensor::from_f64s(&[ax, ay], &[2]);
        let shift = Tensor::from_f64s(&[bx, by], &[2]);
        let (n, ho, wo) = (grid.dim(0), grid.dim(1), grid.dim(2));
        let pix = grid.mul(&scale).add(&shift).reshape(&[n, ho * wo, 2]);
        self.bilinear_sample(&pix)
            .reshape(&[n, self.dim(1), ho, wo])
    }
}
