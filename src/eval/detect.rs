//! Running a detector over scenes and scoring it: the test-time pipeline (no origin shift, `test_n_images`
//! frames, no NeRF targets), predictions per scene, and the indoor mAP at IoU 0.25 and 0.5 (docs/reference.md,
//! "Evaluation: matching").

use crate::config::Config;
use crate::data::Scene;
use crate::data::pipeline::{PipelineConfig, Prefetcher};
use crate::error::Result;
use crate::eval::map::{EvalDet, EvalGt, MapResult, evaluate};
use crate::geometry::Aabb;
use crate::model::detector::Detector;
use crate::model::head::Detection;
use crate::nn::{Ctx, ParamStore};
use crate::tensor::Float;
use crate::train::collective::{Collective, Single};

/// The IoU thresholds reported everywhere.
pub const THRESHOLDS: [f64; 2] = [0.25, 0.5];

/// The pipeline used at test time.
pub fn test_pipeline(cfg: &Config) -> PipelineConfig {
    PipelineConfig {
        n_images: cfg.test_n_images,
        nerf_target_views: 0,
        ..cfg.data.clone()
    }
}

/// The test-time pipeline with one NeRF target view among the frames (novel-view rendering).
pub fn render_pipeline(cfg: &Config) -> PipelineConfig {
    PipelineConfig {
        n_images: cfg.test_n_images + 1,
        nerf_target_views: 1,
        ..test_pipeline(cfg)
    }
}

/// The view-selection seed of scene `i` at test time (fixed, so evaluation is reproducible).
pub fn test_seed(i: usize) -> u64 {
    0x7e57_0000 + i as u64
}

/// One scene's predictions.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct ScenePrediction {
    /// Scene id.
    pub scene: String,
    /// Detections after NMS.
    pub detections: Vec<Detection>,
    /// Source frame indices the model saw.
    pub source_frames: Vec<usize>,
}

/// Predicts every scene (in order), calling `progress(done, total)` after each.
pub fn predict_scenes<T: Float>(
    det: &Detector,
    store: &ParamStore<T>,
    scenes: &[std::sync::Arc<Scene>],
    progress: &mut dyn FnMut(usize, usize),
) -> Result<Vec<ScenePrediction>> {
    predict_shared(det, store, scenes, &Single, progress)
}

/// [`predict_scenes`] shared by the processes of `comm` (docs/distributed.md): rank r predicts scenes r, r + N,
/// r + 2N, ... (each with its own test seed, so a scene's detections do not depend on who predicts it), and every
/// rank gets all predictions in scene order. `progress` counts this rank's scenes.
pub fn predict_shared<T: Float>(
    det: &Detector,
    store: &ParamStore<T>,
    scenes: &[std::sync::Arc<Scene>],
    comm: &dyn Collective,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<Vec<ScenePrediction>> {
    let (n, r) = (comm.size(), comm.rank());
    let mine: Vec<usize> = (r..scenes.len()).step_by(n).collect();
    let jobs = mine
        .iter()
        .map(|&i| (scenes[i].clone(), test_seed(i)))
        .collect();
    let mut out = Vec::with_capacity(mine.len());
    for batch in Prefetcher::new(jobs, test_pipeline(&det.cfg), false) {
        let batch = batch?;
        let ctx = Ctx::new(store, false);
        let o = det.forward(&ctx, &batch);
        out.push(ScenePrediction {
            scene: batch.scene.clone(),
            detections: o.detections,
            source_frames: batch.source_frames.clone(),
        });
        progress(out.len(), mine.len());
    }
    if n == 1 {
        return Ok(out);
    }
    // floats as their bits: the gathered predictions are exactly the ones computed
    let bits: Vec<serde_json::Value> = out.iter().map(prediction_bits).collect();
    let mine_json = serde_json::to_vec(&bits).expect("predictions serialise");
    let mut all: Vec<Option<ScenePrediction>> = vec![None; scenes.len()];
    for (rank, bytes) in comm.all_gather(&mine_json).iter().enumerate() {
        let preds: Vec<serde_json::Value> =
            serde_json::from_slice(bytes).expect("predictions from a rank");
        for (k, p) in preds.iter().enumerate() {
            all[rank + k * n] = Some(prediction_from_bits(p));
        }
    }
    Ok(all
        .into_iter()
        .map(|p| p.expect("every scene predicted"))
        .collect())
}

fn prediction_bits(p: &ScenePrediction) -> serde_json::Value {
    let b = |x: &[f64]| x.iter().map(|v| v.to_bits()).collect::<Vec<u64>>();
    let dets: Vec<serde_json::Value> = p
        .detections
        .iter()
        .map(|d| serde_json::json!([b(&d.center), b(&d.size), d.score.to_bits(), d.label]))
        .collect();
    serde_json::json!({"scene": p.scene, "frames": p.source_frames, "dets": dets})
}

fn prediction_from_bits(v: &serde_json::Value) -> ScenePrediction {
    let f = |x: &serde_json::Value| f64::from_bits(x.as_u64().expect("bits"));
    let v3 = |x: &serde_json::Value| -> [f64; 3] {
        let a = x.as_array().expect("3 values");
        [f(&a[0]), f(&a[1]), f(&a[2])]
    };
    ScenePrediction {
        scene: v["scene"].as_str().expect("scene").to_string(),
        source_frames: serde_json::from_value(v["frames"].clone()).expect("frames"),
        detections: v["dets"]
            .as_array()
            .expect("detections")
            .iter()
            .map(|d| Detection {
                center: v3(&d[0]),
                size: v3(&d[1]),
                score: f(&d[2]),
                label: d[3].as_u64().expect("label") as usize,
            })
            .collect(),
    }
}

/// mAP@0.25 / 0.5 of predictions against their scenes' GT.
pub fn score(preds: &[ScenePrediction], scenes: &[std::sync::Arc<Scene>]) -> MapResult {
    let dets: Vec<Vec<EvalDet>> = preds
        .iter()
        .map(|p| {
            p.detections
                .iter()
                .map(|d| EvalDet {
                    aabb: Aabb::from_center_size(d.center, d.size),
                    score: d.score,
                    label: d.label,
                })
                .collect()
        })
        .collect();
    let gts: Vec<Vec<EvalGt>> = scenes
        .iter()
        .map(|s| {
            s.boxes
                .iter()
                .map(|b| EvalGt {
                    aabb: b.aabb(),
                    label: b.label,
                })
                .collect()
        })
        .collect();
    evaluate(&dets, &gts, &THRESHOLDS)
}

/// The per-class table as text (class, GT count, AP and recall at each threshold, then the means).
pub fn format_table(r: &MapResult, class_names: &[String]) -> String {
    let name = |l: usize| {
        class_names
            .get(l)
            .cloned()
            .unwrap_or_else(|| format!("class {l}"))
    };
    let mut s = format!(
        "{:<16} {:>5} {:>6} {:>8} {:>8} {:>8} {:>8}\n",
        "class", "gt", "dets", "AP@0.25", "AR@0.25", "AP@0.5", "AR@0.5"
    );
    for c in &r.classes {
        s.push_str(&format!(
            "{:<16} {:>5} {:>6} {:>8.4} {:>8.4} {:>8.4} {:>8.4}\n",
            name(c.label),
            c.n_gt,
            c.n_det,
            c.ap[0],
            c.recall[0],
            c.ap[1],
            c.recall[1]
        ));
    }
    s.push_str(&format!(
        "{:<16} {:>5} {:>6} {:>8.4} {:>8.4} {:>8.4} {:>8.4}\n",
        "overall",
        r.classes.iter().map(|c| c.n_gt).sum::<usize>(),
        r.classes.iter().map(|c| c.n_det).sum::<usize>(),
        r.map[0],
        r.mar[0],
        r.map[1],
        r.mar[1]
    ));
    if !r.skipped.is_empty() {
        let names: Vec<String> = r.skipped.iter().map(|&l| name(l)).collect();
        s.push_str(&format!(
            "skipped (predicted, but no GT in these scenes): {}\n",
            names.join(", ")
        ));
    }
    s
}

/// The results as JSON: thresholds, mAP, mAR, per-class AP and recall with names, skipped classes.
pub fn to_json(r: &MapResult, class_names: &[String]) -> serde_json::Value {
    let name = |l: usize| {
        class_names
            .get(l)
            .cloned()
            .unwrap_or_else(|| format!("class {l}"))
    };
    serde_json::json!({
        "thresholds": r.thresholds,
        "mAP": r.map,
        "mAR": r.mar,
        "classes": r.classes.iter().map(|c| serde_json::json!({
            "label": c.label, "name": name(c.label), "n_gt": c.n_gt, "n_det": c.n_det,
            "ap": c.ap, "recall": c.recall,
        })).collect::<Vec<_>>(),
        "skipped": r.skipped.iter().map(|&l| name(l)).collect::<Vec<_>>(),
    })
}

/// One rendered novel view per scene (NeRF models): the test pipeline with one target view, chosen with the
/// scene's fixed seed. Empty when the model has no NeRF branch.
pub fn render_scenes<T: Float>(
    det: &Detector,
    store: &ParamStore<T>,
    scenes: &[std::sync::Arc<Scene>],
) -> Result<Vec<(String, usize, crate::model::nerf::RenderedView)>> {
    if det.nerf.is_none() {
        return Ok(Vec::new());
    }
    let pc = render_pipeline(&det.cfg);
    let mut out = Vec::new();
    for (i, s) in scenes.iter().enumerate() {
        let batch = crate::data::pipeline::prepare(s, &pc, test_seed(i), false)?;
        if let Some(v) = det.render_target(store, &batch, 0) {
            out.push((s.name.clone(), batch.targets[0].frame, v));
        }
    }
    Ok(out)
}

/// Mean PSNR (dB) and mean depth RMSE (m) of rendered views.
pub fn render_scores(
    views: &[(String, usize, crate::model::nerf::RenderedView)],
) -> Option<(f64, f64)> {
    if views.is_empty() {
        return None;
    }
    let n = views.len() as f64;
    Some((
        views.iter().map(|v| v.2.psnr).sum::<f64>() / n,
        views.iter().map(|v| v.2.depth_rmse).sum::<f64>() / n,
    ))
}
