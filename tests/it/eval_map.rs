//! mAP against hand-computed cases (docs/reference.md, "Evaluation: matching").

use go_n3rdet::eval::map::{EvalDet, EvalGt, average_precision, evaluate};
use go_n3rdet::geometry::Aabb;

fn cube(x: f64, s: f64) -> Aabb {
    Aabb::from_center_size([x, 0.0, 0.0], [s, s, s])
}

fn det(b: Aabb, score: f64, label: usize) -> EvalDet {
    EvalDet {
        aabb: b,
        score,
        label,
    }
}

fn gt(b: Aabb, label: usize) -> EvalGt {
    EvalGt { aabb: b, label }
}

#[test]
fn a_perfect_detector_scores_one() {
    let gts = vec![
        vec![gt(cube(0.0, 1.0), 0), gt(cube(3.0, 1.0), 2)],
        vec![gt(cube(1.0, 0.5), 2)],
    ];
    let dets: Vec<Vec<EvalDet>> = gts
        .iter()
        .map(|g| g.iter().map(|b| det(b.aabb, 0.9, b.label)).collect())
        .collect();
    let r = evaluate(&dets, &gts, &[0.25, 0.5]);
    assert_eq!(r.map, vec![1.0, 1.0]);
    assert_eq!(r.mar, vec![1.0, 1.0]);
    assert_eq!(
        r.classes.iter().map(|c| c.label).collect::<Vec<_>>(),
        vec![0, 2]
    );
}

#[test]
fn known_tp_fp_sequence_gives_the_voc_all_points_ap() {
    // 3 GT; detections by score: TP, FP (no overlap), TP, duplicate of the first GT (FP)
    let g = vec![
        gt(cube(0.0, 1.0), 0),
        gt(cube(5.0, 1.0), 0),
        gt(cube(10.0, 1.0), 0),
    ];
    let d = vec![
        det(cube(0.0, 1.0), 0.9, 0),
        det(cube(20.0, 1.0), 0.8, 0),
        det(cube(5.0, 1.0), 0.7, 0),
        det(cube(0.05, 1.0), 0.6, 0),
    ];
    let r = evaluate(&[d], &[g], &[0.25]);
    // recall 1/3, 1/3, 2/3, 2/3; precision 1, 1/2, 2/3, 1/2 -> AP = 1/3 * 1 + 1/3 * 2/3
    let want = (1.0 / 3.0 + (1.0 / 3.0) * (2.0 / 3.0)) as f32 as f64;
    assert!(
        (r.classes[0].ap[0] - want).abs() < 1e-7,
        "{} vs {want}",
        r.classes[0].ap[0]
    );
    assert!((r.classes[0].recall[0] - 2.0 / 3.0).abs() < 1e-12);
    assert_eq!(average_precision(&[0.5, 1.0], &[1.0, 1.0]), 1.0);
}

#[test]
fn thresholds_are_strict_and_duplicates_are_false_positives() {
    // IoU exactly 0.25: [0,1]^3 against [0,1]x[0,1]x[0,0.25]
    let a = Aabb {
        min: [0.0; 3],
        max: [1.0; 3],
    };
    let b = Aabb {
        min: [0.0; 3],
        max: [1.0, 1.0, 0.25],
    };
    assert_eq!(a.iou(&b), 0.25);
    let r = evaluate(&[vec![det(b, 0.5, 1)]], &[vec![gt(a, 1)]], &[0.25, 0.2]);
    assert_eq!(
        r.classes[0].ap,
        vec![0.0, 1.0],
        "IoU 0.25 is not > 0.25, but is > 0.2"
    );
    // two perfect duplicates: one TP, one FP -> precision 1 then 1/2, recall 1 then 1: AP 1, but the FP counts
    let r = evaluate(
        &[vec![det(a, 0.9, 1), det(a, 0.8, 1)]],
        &[vec![gt(a, 1)]],
        &[0.5],
    );
    assert_eq!(r.classes[0].ap[0], 1.0);
    let r2 = evaluate(
        &[vec![det(a, 0.8, 1), det(cube(9.0, 1.0), 0.9, 1)]],
        &[vec![gt(a, 1)]],
        &[0.5],
    );
    assert!(
        (r2.classes[0].ap[0] - 0.5).abs() < 1e-7,
        "an FP ranked first halves the AP"
    );
}

#[test]
fn classes_without_gt_are_skipped_and_classes_without_detections_score_zero() {
    let gts = vec![vec![gt(cube(0.0, 1.0), 0), gt(cube(4.0, 1.0), 3)]];
    let dets = vec![vec![
        det(cube(0.0, 1.0), 0.9, 0),
        det(cube(8.0, 1.0), 0.9, 5),
    ]];
    let r = evaluate(&dets, &gts, &[0.25, 0.5]);
    assert_eq!(
        r.skipped,
        vec![5],
        "class 5 is predicted but absent from the GT"
    );
    assert_eq!(r.classes.len(), 2);
    assert_eq!(r.classes[1].label, 3);
    assert_eq!(r.classes[1].ap, vec![0.0, 0.0]);
    assert_eq!(r.map, vec![0.5, 0.5]);
    assert!(r.map.iter().all(|v| v.is_finite()));
}
