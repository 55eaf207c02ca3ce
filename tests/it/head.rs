//! Head and volume pieces against hand-built cases and independent computations: target assignment, focal and
//! IoU losses, NMS, the valid-mask rule, and PEOM with zero and with known offsets.

use go_n3rdet::Tensor;
use go_n3rdet::data::GtBox;
use go_n3rdet::geometry::Aabb;
use go_n3rdet::model::head::{
    aligned_iou, assign, centerness_of, focal_loss_sum, level_points, level_valid_mask, nms,
};

const O: [f64; 3] = [0.0, 0.0, 0.5];
const N0: [usize; 3] = [40, 40, 16];
const V0: [f64; 3] = [0.16, 0.16, 0.2];

fn gt(center: [f64; 3], size: [f64; 3], label: usize) -> GtBox {
    GtBox {
        center,
        size,
        label,
    }
}

fn all_points() -> (Vec<[f64; 3]>, Vec<usize>) {
    let mut pts = Vec::new();
    let mut lv = Vec::new();
    for l in 0..3 {
        let f = (1 << l) as f64;
        let p = level_points(
            O,
            [N0[0] >> l, N0[1] >> l, N0[2] >> l],
            [V0[0] * f, V0[1] * f, V0[2] * f],
        );
        lv.extend(std::iter::repeat_n(l, p.len()));
        pts.extend(p);
    }
    (pts, lv)
}

fn inside(p: &[f64; 3], c: [f64; 3], s: [f64; 3]) -> bool {
    (0..3).all(|k| p[k] > c[k] - s[k] / 2.0 && p[k] < c[k] + s[k] / 2.0)
}

#[test]
fn assignment_picks_the_level_before_the_first_sparse_one() {
    let (pts, lv) = all_points();
    assert_eq!(pts.len(), 29200);
    // 2.0 x 2.0 x 1.6 m: many points at levels 0 and 1 (>= 27), few at level 2 (< 27) -> level 1
    let (c, s) = ([0.05, 0.05, 0.55], [2.0, 2.0, 1.6]);
    let counts: Vec<usize> = (0..3)
        .map(|l| {
            (0..pts.len())
                .filter(|&i| lv[i] == l && inside(&pts[i], c, s))
                .count()
        })
        .collect();
    assert!(
        counts[0] >= 27 && counts[1] >= 27 && counts[2] < 27,
        "test box must span levels: {counts:?}"
    );
    let t = assign(&pts, &lv, 3, &[gt(c, s, 4)], 27, 18);
    let pos: Vec<usize> = (0..pts.len()).filter(|&i| t.labels[i] >= 0).collect();
    assert!(
        pos.iter()
            .all(|&i| lv[i] == 1 && inside(&pts[i], c, s) && t.labels[i] == 4)
    );
    let ctr = |i: usize| {
        let p = pts[i];
        centerness_of(&[
            p[0] - (c[0] - s[0] / 2.0),
            c[0] + s[0] / 2.0 - p[0],
            p[1] - (c[1] - s[1] / 2.0),
            c[1] + s[1] / 2.0 - p[1],
            p[2] - (c[2] - s[2] / 2.0),
            c[2] + s[2] / 2.0 - p[2],
        ])
    };
    // top-18 by centreness, strictly above the 19th largest: at most 18, fewer when the 18th ties the 19th
    let mut all: Vec<f64> = (0..pts.len())
        .filter(|&i| lv[i] == 1 && inside(&pts[i], c, s))
        .map(ctr)
        .collect();
    all.sort_by(|a, b| b.partial_cmp(a).unwrap());
    let expected = all.iter().filter(|&&v| v > all[18]).count();
    assert!(expected <= 18 && expected > 0);
    assert_eq!(pos.len(), expected);
    let min_kept = pos.iter().map(|&i| ctr(i)).fold(f64::INFINITY, f64::min);
    let max_dropped = (0..pts.len())
        .filter(|&i| lv[i] == 1 && inside(&pts[i], c, s) && t.labels[i] < 0)
        .map(ctr)
        .fold(0.0, f64::max);
    assert!(min_kept > max_dropped);
    // targets are the GT corners, centreness its formula
    for &i in &pos {
        let b = t.boxes[i];
        for k in 0..3 {
            assert!(
                (b[k] - (c[k] - s[k] / 2.0)).abs() < 1e-12
                    && (b[k + 3] - (c[k] + s[k] / 2.0)).abs() < 1e-12
            );
        }
        assert!((t.centerness[i] - ctr(i)).abs() < 1e-12);
    }
}

#[test]
fn assignment_small_box_wins_overlaps_and_outside_boxes_get_nothing() {
    let (pts, lv) = all_points();
    // a small chair-sized box inside a large table-sized one, and a box outside the grid
    let small = gt([0.4, 0.4, 0.5], [0.5, 0.5, 0.6], 2);
    let big = gt([0.3, 0.3, 0.5], [1.2, 1.2, 0.8], 4);
    let outside = gt([10.0, 10.0, 0.5], [1.0, 1.0, 1.0], 7);
    let t = assign(&pts, &lv, 3, &[big, small, outside], 27, 18);
    let by_label = |l: i64| {
        (0..pts.len())
            .filter(|&i| t.labels[i] == l)
            .collect::<Vec<_>>()
    };
    assert!(
        by_label(7).is_empty(),
        "a box outside the grid gets no positives"
    );
    let small_pos = by_label(2);
    assert!(!small_pos.is_empty());
    // every point inside both boxes (and selected for both) went to the smaller one
    for &i in &small_pos {
        assert!(inside(&pts[i], small.center, small.size));
    }
    assert!(
        by_label(4)
            .iter()
            .all(|&i| !inside(&pts[i], small.center, small.size) || lv[i] != 0),
        "overlap goes to the smaller box"
    );
    // no boxes: all negative
    let t0 = assign(&pts, &lv, 3, &[], 27, 18);
    assert!(t0.labels.iter().all(|&l| l == -1));
}

#[test]
fn focal_and_iou_losses_match_their_formulas() {
    let x: [f64; 5] = [-3.0, -0.5, 0.0, 1.2, 4.0];
    let t = [0.0, 1.0, 0.0, 1.0, 0.0];
    let (g, a) = (2.0, 0.25);
    let want: f64 = x
        .iter()
        .zip(&t)
        .map(|(&x, &t)| {
            let q = 1.0 / (1.0 + (-x).exp());
            if t == 1.0 {
                -a * (1.0 - q).powf(g) * q.ln()
            } else {
                -(1.0 - a) * q.powf(g) * (1.0 - q).ln()
            }
        })
        .sum();
    let got = focal_loss_sum(
        &Tensor::<f64>::from_f64s(&x, &[5, 1]),
        &Tensor::from_f64s(&t, &[5, 1]),
        g,
        a,
    )
    .item();
    assert!((got - want).abs() < 1e-12, "{got} vs {want}");
    // IoU: unit-overlap cubes of side 2 -> 1 / 15; disjoint -> 0; identical -> 1
    let a = Tensor::<f64>::from_f64s(
        &[
            0., 0., 0., 2., 2., 2., 0., 0., 0., 1., 1., 1., 0., 0., 0., 1., 2., 3.,
        ],
        &[3, 6],
    );
    let b = Tensor::<f64>::from_f64s(
        &[
            1., 1., 1., 3., 3., 3., 5., 5., 5., 6., 6., 6., 0., 0., 0., 1., 2., 3.,
        ],
        &[3, 6],
    );
    let iou = aligned_iou(&a, &b).to_vec();
    assert!((iou[0] - 1.0 / 15.0).abs() < 1e-12 && iou[1] == 0.0 && (iou[2] - 1.0).abs() < 1e-12);
}

#[test]
fn nms_is_class_aware_and_greedy() {
    let bx = |x: f64| Aabb::from_center_size([x, 0.0, 0.0], [1.0, 1.0, 1.0]);
    // 0 and 1 overlap (IoU 0.6/1.4 = 0.43), 1 and 2 overlap, 0 and 2 barely (IoU 0.2/1.8 = 0.11); 3 is another
    // class on top of 0
    let boxes = [bx(0.0), bx(0.4), bx(0.8), bx(0.0)];
    let scores = [0.9, 0.8, 0.7, 0.6];
    let labels = [1, 1, 1, 2];
    let keep = nms(&boxes, &scores, &labels, 0.25);
    // 0 kept, 1 suppressed by 0, 2 survives (IoU with 0 is 0.11), 3 kept (other class)
    assert_eq!(keep, vec![0, 2, 3]);
    // a threshold above every IoU keeps everything
    assert_eq!(nms(&boxes, &scores, &labels, 0.99).len(), 4);
}

#[test]
fn valid_mask_follows_the_reference_rounding_rule() {
    let mut r = go_n3rdet::SeededRng::new(3);
    let counts: Vec<u32> = (0..40 * 40 * 16)
        .map(|_| {
            if r.uniform() < 0.3 {
                r.below(3) as u32
            } else {
                0
            }
        })
        .collect();
    let at = |x: usize, y: usize, z: usize| counts[(x * 40 + y) * 16 + z];
    assert_eq!(
        level_valid_mask(&counts, N0, N0),
        counts.iter().map(|&c| c >= 1).collect::<Vec<_>>()
    );
    for (l, off, step) in [(1usize, 0usize, 2usize), (2, 1, 4)] {
        let s = [40 >> l, 40 >> l, 16 >> l];
        let m = level_valid_mask(&counts, N0, s);
        for x in 0..s[0] {
            for y in 0..s[1] {
                for z in 0..s[2] {
                    let mut sum = 0;
                    for a in 0..2 {
                        for b in 0..2 {
                            for c in 0..2 {
                                sum +=
                                    at(x * step + off + a, y * step + off + b, z * step + off + c);
                            }
                        }
                    }
                    assert_eq!(
                        m[(x * s[1] + y) * s[2] + z],
                        sum >= 5,
                        "level {l} at ({x},{y},{z})"
                    );
                }
            }
        }
    }
}
