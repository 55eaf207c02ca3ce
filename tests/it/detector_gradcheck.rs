//! Gradient check in f64 of the whole `tiny` detection loss with respect to a sample of parameters from every
//! module: backbone, FPN, PEOM offset MLP and encoder, 3D neck, head. PEOM selects a view per voxel (a discrete
//! choice), so the loss is piecewise smooth: up to two elements that sit within eps of a switch are skipped.

use go_n3rdet::autograd::gradcheck::{GradcheckOpts, gradcheck};
use go_n3rdet::config::Config;
use go_n3rdet::model::Detector;
use go_n3rdet::nn::Ctx;
use go_n3rdet::{SeededRng, Tensor};

#[test]
fn whole_tiny_detection_loss_matches_finite_differences() {
    let mut cfg = Config::load("tiny").unwrap();
    cfg.data.n_images = 3;
    cfg.nerf = None; // the detection path alone; tests/it/nerf.rs checks the loss with the NeRF branch
    let (_dir, batch) = crate::common::tiny_scene_batch(&cfg, 4);
    let (det, mut store) = Detector::new::<f64>(&cfg, 0);
    // move the offset MLP's output layer off zero so that gradients reach its first layer and the offsets matter
    let w2 = Tensor::<f64>::randn(
        &[2, cfg.volume.offset_hidden],
        0.0,
        0.05,
        &mut SeededRng::new(3),
    );
    store.set("volume.peom.offset_mlp.2.weight", w2).unwrap();
    let names = [
        "backbone.layer2.0.conv1.weight",
        "backbone.layer4.1.conv2.weight",
        "neck.lateral_convs.0.conv.weight",
        "neck.fpn_convs.0.conv.bias",
        "volume.peom.offset_mlp.0.weight",
        "volume.peom.offset_mlp.2.weight",
        "volume.peom.pos_encoder.0.weight",
        "volume.peom.pos_encoder.2.bias",
        "neck_3d.down_layer_1.0.conv0.conv.weight",
        "neck_3d.up_block_1.0.weight",
        "neck_3d.out_block_0.0.weight",
        "bbox_head.conv_reg.weight",
        "bbox_head.conv_cls.bias",
        "bbox_head.scales.1.scale",
    ];
    let inputs: Vec<Tensor<f64>> = names.iter().map(|n| store.get(n).detach()).collect();
    let f = |xs: &[Tensor<f64>]| {
        let mut s = store.clone();
        for (n, x) in names.iter().zip(xs) {
            s.set_tracked(n, x.clone());
        }
        let out = det.forward(&Ctx::new(&s, true), &batch);
        out.total_loss()
    };
    let loss = f(&inputs).item();
    assert!(loss.is_finite() && loss > 0.0);
    let opts = GradcheckOpts {
        eps: 1e-6,
        atol: 1e-8,
        rtol: 1e-4,
        seed: 1,
        max_elems: 3,
        max_discontinuities: 2,
    };
    if let Err(e) = gradcheck(f, &inputs, opts) {
        panic!("{} ({}): {e}", names[e.input], e.input);
    }
}
