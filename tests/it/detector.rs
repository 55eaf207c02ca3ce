//! The detection path end to end on the `tiny` preset: losses, gradients to every module, determinism across
//! thread counts, and inference output.

use crate::common::in_pool;
use go_n3rdet::config::Config;
use go_n3rdet::data::pipeline::ViewBatch;
use go_n3rdet::model::Detector;
use go_n3rdet::nn::Ctx;

fn tiny_batch(cfg: &Config) -> (tempfile::TempDir, ViewBatch) {
    crate::common::tiny_scene_batch(cfg, 1)
}

/// Named loss values and named gradient bits of one training step.
type StepResult = (Vec<(String, f32)>, Vec<(String, Vec<u32>)>);

fn step(cfg: &Config, batch: &ViewBatch) -> StepResult {
    let (losses, grads) = step_as::<f32>(cfg, batch);
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect();
    (
        losses,
        grads.iter().map(|(n, g)| (n.clone(), bits(g))).collect(),
    )
}

/// Named loss values and named gradients of one training step in `T`.
type Step<T> = (Vec<(String, T)>, Vec<(String, Vec<T>)>);

fn step_as<T: go_n3rdet::Float>(cfg: &Config, batch: &ViewBatch) -> Step<T> {
    let (det, store) = Detector::new::<T>(cfg, 0);
    let ctx = Ctx::new(&store, true);
    let out = det.forward(&ctx, batch);
    out.total_loss().backward();
    let losses = out
        .losses
        .iter()
        .map(|(n, t)| (n.clone(), t.item()))
        .collect();
    let grads = store
        .entries()
        .iter()
        .filter_map(|e| e.value.grad().map(|g| (e.name.clone(), g.to_vec())))
        .collect();
    (losses, grads)
}

#[test]
fn tiny_training_step_gives_finite_losses_and_gradients_to_every_module() {
    let cfg = Config::load("tiny").unwrap();
    let (_d, batch) = tiny_batch(&cfg);
    let (losses, grads) = step(&cfg, &batch);
    let names: Vec<&str> = losses.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(
        names,
        [
            "cls_loss",
            "bbox_loss",
            "nvs_loss",
            "depth_loss",
            "opacity_loss"
        ]
    );
    for (n, v) in &losses {
        assert!(v.is_finite() && *v > 0.0, "{n} = {v}");
    }
    let has = |prefix: &str| {
        grads
            .iter()
            .any(|(n, g)| n.starts_with(prefix) && g.iter().any(|&b| f32::from_bits(b) != 0.0))
    };
    for m in [
        "backbone.layer2.",
        "backbone.layer4.",
        "neck.lateral_convs.0",
        "neck.fpn_convs.0",
        "volume.peom.offset_mlp.2",
        "volume.peom.pos_encoder.2",
        "neck_3d.down_layer_2",
        "neck_3d.up_block_1",
        "bbox_head.conv_cls",
        "bbox_head.conv_reg",
        "bbox_head.scales.0",
        "mapping",
        "nerf_mlp.mlp.base.hidden_layers.0",
        "nerf_mlp.mlp.sigma_layer",
        "nerf_mlp.mlp.rgb_layer.output_layer",
    ] {
        assert!(has(m), "no gradient reached {m}");
    }
    // frozen stem and layer1 get none
    assert!(
        !grads
            .iter()
            .any(|(n, _)| n.starts_with("backbone.conv1") || n.starts_with("backbone.layer1."))
    );
    // the offset MLP's output layer starts at zero, so its first layer's gradient is exactly zero at step 0
    // but present (it flows once the output layer has moved)
    assert!(
        grads
            .iter()
            .any(|(n, _)| n == "volume.peom.offset_mlp.0.weight")
    );
    // BN affine parameters of the backbone are frozen
    assert!(
        !grads
            .iter()
            .any(|(n, _)| n.starts_with("backbone.") && n.contains("bn"))
    );
}

#[test]
fn tiny_step_is_bit_identical_with_1_and_2_threads() {
    let cfg = Config::load("tiny").unwrap();
    let (_d, batch) = tiny_batch(&cfg);
    let a = in_pool(1, || step(&cfg, &batch));
    let b = in_pool(2, || step(&cfg, &batch));
    assert_eq!(
        a.0.iter()
            .map(|(n, v)| (n.clone(), v.to_bits()))
            .collect::<Vec<_>>(),
        b.0.iter()
            .map(|(n, v)| (n.clone(), v.to_bits()))
            .collect::<Vec<_>>()
    );
    assert_eq!(a.1.len(), b.1.len());
    for ((na, ga), (nb, gb)) in a.1.iter().zip(&b.1) {
        assert_eq!(na, nb);
        assert!(ga == gb, "gradient of {na} differs between 1 and 2 threads");
    }
}

#[test]
fn per_view_recomputation_gives_the_same_losses_and_gradients() {
    // docs/decisions.md, "Memory and time at paper scale": `backbone.recompute` checkpoints each view's backbone +
    // FPN; the step must not change (f64,
    // everything on, three views so that contributions from several recomputed views are summed)
    let mut cfg = Config::load("tiny").unwrap();
    cfg.data.n_images = 3;
    let (_d, batch) = tiny_batch(&cfg);
    let plain = step_as::<f64>(&cfg, &batch);
    cfg.backbone.recompute = true;
    let recomputed = step_as::<f64>(&cfg, &batch);
    for ((na, a), (nb, b)) in plain.0.iter().zip(&recomputed.0) {
        assert_eq!(na, nb);
        assert!((a - b).abs() <= 1e-12 * a.abs(), "{na}: {a} vs {b}");
    }
    let names = |s: &Step<f64>| s.1.iter().map(|g| g.0.clone()).collect::<Vec<_>>();
    assert_eq!(names(&plain), names(&recomputed));
    assert!(
        names(&plain)
            .iter()
            .any(|n| n.starts_with("backbone.layer4."))
    );
    for ((n, a), (_, b)) in plain.1.iter().zip(&recomputed.1) {
        let scale = a.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let diff = a
            .iter()
            .zip(b)
            .fold(0.0f64, |m, (x, y)| m.max((x - y).abs()));
        assert!(
            diff <= 1e-10 * scale.max(1e-30),
            "{n}: max diff {diff:e}, scale {scale:e}"
        );
    }
    // and still bit-identical with 1 and 2 threads
    let a = in_pool(1, || step(&cfg, &batch));
    let b = in_pool(2, || step(&cfg, &batch));
    assert_eq!(a, b, "recomputed step differs between 1 and 2 threads");
}

#[test]
fn recomputation_needs_eval_mode_batch_norm() {
    let mut cfg = Config::load("small").unwrap();
    cfg.backbone.recompute = true;
    let e = cfg.validate().unwrap_err().to_string();
    assert!(
        e.contains("backbone.recompute") && e.contains("norm_eval"),
        "{e}"
    );
    cfg.backbone.norm_eval = true;
    assert!(cfg.validate().is_ok());
}

#[test]
fn eval_mode_returns_scored_boxes() {
    let cfg = Config::load("tiny").unwrap();
    let (_d, batch) = tiny_batch(&cfg);
    let (det, store) = Detector::new::<f32>(&cfg, 0);
    let out = det.forward(&Ctx::new(&store, false), &batch);
    assert!(out.losses.is_empty());
    // untrained: the prior probability 0.01 is at the score threshold, so few or no boxes pass
    for d in &out.detections {
        assert!(d.score > 0.01 && d.size.iter().all(|&s| s > 0.0) && d.label < 18);
    }
}
