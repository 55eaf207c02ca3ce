//! The detection path end to end on the `tiny` preset: losses, gradients to every module, determinism across
//! thread counts, and inference output.

mod common;
use common::in_pool;
use go_n3rdet::config::Config;
use go_n3rdet::data::pipeline::ViewBatch;
use go_n3rdet::model::Detector;
use go_n3rdet::nn::Ctx;

fn tiny_batch(cfg: &Config) -> (tempfile::TempDir, ViewBatch) {
    common::tiny_scene_batch(cfg, 1)
}

/// Named loss values and named gradient bits of one training step.
type StepResult = (Vec<(String, f32)>, Vec<(String, Vec<u32>)>);

fn step(cfg: &Config, batch: &ViewBatch) -> StepResult {
    let (det, store) = Detector::new::<f32>(cfg, 0);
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
        .filter_map(|e| {
            e.value.grad().map(|g| {
                (
                    e.name.clone(),
                    g.data().iter().map(|v| v.to_bits()).collect(),
                )
            })
        })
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
