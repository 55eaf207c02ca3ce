//! mAP@0.25 / mAP@0.5 with the reference's indoor semantics (docs/reference.md, "Evaluation: matching"): per class,
//! all scenes pooled,
//! detections by descending score, each matched to the same-scene GT of highest IoU (strictly greater wins,
//! so the first index on ties), a TP when IoU > τ strictly and that GT is not yet matched at τ (duplicates are
//! FPs, no fallback to the second-best GT), VOC all-points AP, mAP the plain mean over classes, mAR the mean of
//! final recalls. Deviation: a class that is predicted but has no GT anywhere would make the reference's mAP
//! NaN; it is skipped and reported instead.

use crate::geometry::Aabb;

/// One detection for evaluation.
#[derive(Clone, Copy, Debug)]
pub struct EvalDet {
    /// Box.
    pub aabb: Aabb,
    /// Score.
    pub score: f64,
    /// Class.
    pub label: usize,
}

/// One GT box for evaluation.
#[derive(Clone, Copy, Debug)]
pub struct EvalGt {
    /// Box.
    pub aabb: Aabb,
    /// Class.
    pub label: usize,
}

/// Per-class results.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct ClassResult {
    /// Class label.
    pub label: usize,
    /// GT boxes of the class over all scenes.
    pub n_gt: usize,
    /// Detections of the class over all scenes.
    pub n_det: usize,
    /// AP at each threshold.
    pub ap: Vec<f64>,
    /// Final recall at each threshold.
    pub recall: Vec<f64>,
}

/// All results.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct MapResult {
    /// IoU thresholds.
    pub thresholds: Vec<f64>,
    /// Classes with GT, in label order.
    pub classes: Vec<ClassResult>,
    /// Mean AP per threshold over `classes`.
    pub map: Vec<f64>,
    /// Mean final recall per threshold.
    pub mar: Vec<f64>,
    /// Classes that were predicted but have no GT anywhere (skipped, not NaN).
    pub skipped: Vec<usize>,
}

/// VOC2010+ all-points AP from cumulative recall and precision (docs/reference.md, "Evaluation: AP integration").
pub fn average_precision(recall: &[f64], precision: &[f64]) -> f64 {
    let mut mrec = vec![0.0];
    mrec.extend_from_slice(recall);
    mrec.push(1.0);
    let mut mpre = vec![0.0];
    mpre.extend_from_slice(precision);
    mpre.push(0.0);
    for i in (1..mpre.len()).rev() {
        mpre[i - 1] = mpre[i - 1].max(mpre[i]);
    }
    let mut ap = 0.0;
    for i in 0..mrec.len() - 1 {
        if mrec[i + 1] != mrec[i] {
            ap += (mrec[i + 1] - mrec[i]) * mpre[i + 1];
        }
    }
    ap as f32 as f64 // stored as float32 in the reference
}

/// Evaluates detections against GT, scene by scene (`dets[s]`, `gts[s]`), at the given IoU thresholds.
pub fn evaluate(dets: &[Vec<EvalDet>], gts: &[Vec<EvalGt>], thresholds: &[f64]) -> MapResult {
    assert_eq!(
        dets.len(),
        gts.len(),
        "evaluate: one detection list and one GT list per scene"
    );
    let max_label = dets
        .iter()
        .flatten()
        .map(|d| d.label)
        .chain(gts.iter().flatten().map(|g| g.label))
        .max();
    let mut classes = Vec::new();
    let mut skipped = Vec::new();
    for label in 0..max_label.map_or(0, |m| m + 1) {
        let n_gt: usize = gts
            .iter()
            .map(|g| g.iter().filter(|b| b.label == label).count())
            .sum();
        let mut cd: Vec<(usize, &EvalDet)> = dets
            .iter()
            .enumerate()
            .flat_map(|(s, d)| {
                d.iter()
                    .filter(move |x| x.label == label)
                    .map(move |x| (s, x))
            })
            .collect();
        if n_gt == 0 {
            if !cd.is_empty() {
                skipped.push(label);
            }
            continue;
        }
        // descending score; stable, so ties keep scene-then-index order
        cd.sort_by(|a, b| {
            b.1.score
                .partial_cmp(&a.1.score)
                .unwrap_or(std::cmp::Ordering::Equal)
        });
        let scene_gt: Vec<Vec<&EvalGt>> = gts
            .iter()
            .map(|g| g.iter().filter(|b| b.label == label).collect())
            .collect();
        let mut ap = Vec::new();
        let mut rec = Vec::new();
        for &thr in thresholds {
            let mut matched: Vec<Vec<bool>> =
                scene_gt.iter().map(|g| vec![false; g.len()]).collect();
            let (mut tp, mut fp) = (0usize, 0usize);
            let mut recall = Vec::with_capacity(cd.len());
            let mut precision = Vec::with_capacity(cd.len());
            for (s, d) in &cd {
                let mut best = (f64::NEG_INFINITY, usize::MAX);
                for (j, g) in scene_gt[*s].iter().enumerate() {
                    let iou = d.aabb.iou(&g.aabb);
                    if iou > best.0 {
                        best = (iou, j);
                    }
                }
                if best.1 != usize::MAX && best.0 > thr && !matched[*s][best.1] {
                    matched[*s][best.1] = true;
                    tp += 1;
                } else {
                    fp += 1;
                }
                recall.push(tp as f64 / n_gt as f64);
                precision.push(tp as f64 / ((tp + fp) as f64).max(f64::EPSILON));
            }
            ap.push(average_precision(&recall, &precision));
            rec.push(recall.last().copied().unwrap_or(0.0));
        }
        classes.push(ClassResult {
            label,
            n_gt,
            n_det: cd.len(),
            ap,
            recall: rec,
        });
    }
    let k = classes.len().max(1) as f64;
    let map = (0..thresholds.len())
        .map(|t| classes.iter().map(|c| c.ap[t]).sum::<f64>() / k)
        .collect();
    let mar = (0..thresholds.len())
        .map(|t| classes.iter().map(|c| c.recall[t]).sum::<f64>() / k)
        .collect();
    MapResult {
        thresholds: thresholds.to_vec(),
        classes,
        map,
        mar,
        skipped,
    }
}
