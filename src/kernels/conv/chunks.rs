//! How a convolution's output columns are cut into chunks: an item's positions in tiles when they are many
//! (so that the im2col workspace stays within its budget), or several whole items side by side when they are
//! few; and the runs of contiguous columns inside a chunk.

use super::geom::ConvGeom;
use crate::kernels::tuning::POINTWISE_PER_ITEM;

/// One run of output positions along a row: columns j..j+run of the tile, output row (oz, oy), starting at
/// output x = ox.
pub(super) struct Run {
    pub(super) j: usize,
    pub(super) oz: usize,
    pub(super) oy: usize,
    pub(super) ox: usize,
    pub(super) run: usize,
}

/// Splits tile columns p0..p0+cols into runs along output rows.
pub(super) fn runs(g: &ConvGeom, p0: usize, cols: usize) -> Vec<Run> {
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
pub(super) fn run_span(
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

/// Output positions p0..p0+cols of batch item `b`, at column `off` of a chunk.
pub(super) struct Seg {
    pub(super) b: usize,
    pub(super) p0: usize,
    pub(super) cols: usize,
    pub(super) off: usize,
}

/// The column chunks one convolution is computed in, each at most `tile` columns wide: an item's positions
/// in tiles when they are many, or several whole items side by side when they are few (deep layers with few
/// positions per view then still make one wide product, parallel across views). The plan depends only on
/// the geometry and the budget, not on the thread count.
pub(super) fn chunks(g: &ConvGeom, tile: usize) -> Vec<(usize, Vec<Seg>)> {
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

/// The chunk's one segment when it is a plain column range of one item.
pub(super) fn single(segs: &[Seg]) -> Option<&Seg> {
    (segs.len() == 1).then(|| &segs[0])
}
