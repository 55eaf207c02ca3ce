//! Verbs that run a trained model: `eval` (mAP on a split), `predict` (boxes of one scene) and `render` (a NeRF
//! novel view).

use std::path::PathBuf;
use std::sync::Arc;

use clap::Args;
use go_n3rdet::data::io::write_atomic;
use go_n3rdet::data::pipeline::prepare;
use go_n3rdet::data::read_scene;
use go_n3rdet::error::{Error, Result};
use go_n3rdet::eval::detect::{
    format_table, predict_scenes, predict_shared, render_pipeline, render_scenes, render_scores,
    score, to_json,
};
use go_n3rdet::train::trainer::load_split;
use go_n3rdet::viz::preview::detection_sheet;
use go_n3rdet::viz::render_sheet;
use serde_json::json;

use super::{LayoutArg, layout_of, load_model, processes, progress_bar, run_shared};

/// Flags of `eval`.
#[derive(Args)]
pub struct EvalArgs {
    /// Checkpoint (from `train`, `demo` or `import`).
    #[arg(long)]
    checkpoint: PathBuf,
    /// Data root.
    #[arg(long)]
    data: PathBuf,
    /// Split.
    #[arg(long, default_value = "val")]
    split: String,
    /// Also write the results as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Layout (default: detected).
    #[arg(long, value_enum)]
    layout: Option<LayoutArg>,
}

/// Flags of `predict`.
#[derive(Args)]
pub struct PredictArgs {
    /// Checkpoint.
    #[arg(long)]
    checkpoint: PathBuf,
    /// Data root holding the scene.
    #[arg(long)]
    data: PathBuf,
    /// Scene id.
    #[arg(long)]
    scene: String,
    /// Output folder (predictions.json, detections.png).
    #[arg(long)]
    out: PathBuf,
    /// Minimum score of the boxes drawn (all are written to JSON).
    #[arg(long, default_value_t = 0.3)]
    min_score: f64,
    /// Layout (default: detected).
    #[arg(long, value_enum)]
    layout: Option<LayoutArg>,
}

/// Flags of `render`.
#[derive(Args)]
pub struct RenderArgs {
    /// Checkpoint of a model with a NeRF branch.
    #[arg(long)]
    checkpoint: PathBuf,
    /// Data root holding the scene.
    #[arg(long)]
    data: PathBuf,
    /// Scene id.
    #[arg(long)]
    scene: String,
    /// Output PNG.
    #[arg(long)]
    out: PathBuf,
    /// Seed of the view choice (which frame is the target).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Layout (default: detected).
    #[arg(long, value_enum)]
    layout: Option<LayoutArg>,
}

/// `go-n3rdet eval`: the per-class table, novel-view scores when the model has a NeRF branch, optional JSON.
pub fn cmd_eval(a: EvalArgs) -> Result<()> {
    let layout = layout_of(a.layout, &a.data);
    let (ck, det) = load_model(&a.checkpoint)?;
    let scenes = load_split(&a.data, &a.split, layout)?;
    let comm = processes()?;
    let comm = comm.as_ref();
    let bar = progress_bar("eval {bar:30} {pos}/{len} scenes  {elapsed}");
    let preds = run_shared(comm, || {
        predict_shared(&det, &ck.store, &scenes, comm, &mut |d, n| {
            bar.set_length(n as u64);
            bar.set_position(d as u64)
        })
    })?;
    bar.finish_and_clear();
    if !comm.is_root() {
        return Ok(()); // rank 0 reports
    }
    let r = score(&preds, &scenes);
    let classes = scenes[0].classes.clone();
    say_raw!("{}", format_table(&r, &classes));
    let views = render_scenes(&det, &ck.store, &scenes)?;
    let nvs = render_scores(&views);
    if let Some((psnr, rmse)) = nvs {
        say!(
            "novel views ({} scenes): PSNR {psnr:.2} dB, depth RMSE {rmse:.3} m",
            views.len()
        );
    }
    if let Some(j) = &a.json {
        let mut v = to_json(&r, &classes);
        if let Some((psnr, rmse)) = nvs {
            v["novel_view_psnr"] = json!(psnr);
            v["novel_view_depth_rmse"] = json!(rmse);
        }
        let text = serde_json::to_string_pretty(&v).expect("json");
        write_atomic(j, text.as_bytes())?;
        say!("wrote {}", j.display());
    }
    Ok(())
}

/// `go-n3rdet predict`: every detection to `predictions.json`, those above `--min-score` drawn on six views.
pub fn cmd_predict(a: PredictArgs) -> Result<()> {
    let layout = layout_of(a.layout, &a.data);
    let (ck, det) = load_model(&a.checkpoint)?;
    let s = Arc::new(read_scene(&a.data, &a.scene, layout)?);
    for w in &s.warnings {
        eprintln!("warning: {w}");
    }
    let preds = predict_scenes(&det, &ck.store, std::slice::from_ref(&s), &mut |_, _| {})?;
    let p = &preds[0];
    let out = &a.out;
    std::fs::create_dir_all(out).map_err(|e| Error::at(out, format!("cannot create: {e}")))?;
    let boxes: Vec<serde_json::Value> = p
        .detections
        .iter()
        .map(|d| {
            json!({"center": d.center, "size": d.size, "score": d.score,
                "label": d.label, "class": s.classes.get(d.label)})
        })
        .collect();
    let jp = out.join("predictions.json");
    let text = serde_json::to_string_pretty(&json!({"scene": s.name, "detections": boxes}));
    write_atomic(&jp, text.expect("json").as_bytes())?;
    let shown = 6.min(s.frames.len());
    let frames: Vec<usize> = (0..shown).map(|i| i * s.frames.len() / shown).collect();
    let pp = out.join("detections.png");
    detection_sheet(&s, &frames, &p.detections, a.min_score)?.save_png(&pp)?;
    say!(
        "{} detections ({} with score >= {}); wrote {} and {}",
        p.detections.len(),
        p.detections
            .iter()
            .filter(|d| d.score >= a.min_score)
            .count(),
        a.min_score,
        jp.display(),
        pp.display()
    );
    Ok(())
}

/// `go-n3rdet render`: one target view rendered by the NeRF branch beside its ground truth, with PSNR and depth
/// RMSE.
pub fn cmd_render(a: RenderArgs) -> Result<()> {
    let layout = layout_of(a.layout, &a.data);
    let (ck, det) = load_model(&a.checkpoint)?;
    if det.nerf.is_none() {
        return Err(Error::at(
            &a.checkpoint,
            format!(
                "config '{}' has no NeRF branch, so nothing can be rendered",
                ck.config.name
            ),
        ));
    }
    let scene = &a.scene;
    let s = read_scene(&a.data, scene, layout)?;
    let batch = prepare(&s, &render_pipeline(&ck.config), a.seed, false)?;
    let v = det
        .render_target(&ck.store, &batch, 0)
        .ok_or_else(|| Error::msg(format!("scene {scene}: no target view")))?;
    let frame = &s.frames[batch.targets[0].frame].name;
    render_sheet(&v, &format!("{scene} frame {frame}")).save_png(&a.out)?;
    say!(
        "rendered frame {frame} of {scene}: PSNR {:.2} dB, depth RMSE {:.3} m; wrote {}",
        v.psnr,
        v.depth_rmse,
        a.out.display()
    );
    Ok(())
}
