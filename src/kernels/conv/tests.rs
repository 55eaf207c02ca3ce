//! Unit tests of the chunk plan and the direct grid.

use super::chunks::chunks;
use super::geom::ConvGeom;
use super::phases::DirectGrid;
use super::policy::direct_applies;
use crate::kernels::tuning::POINTWISE_PER_ITEM;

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
    assert!(
        plan.iter().enumerate().all(|(b, (w, segs))| *w == 2700
            && segs.len() == 1
            && segs[0].b == b
            && segs[0].p0 == 0)
    );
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
