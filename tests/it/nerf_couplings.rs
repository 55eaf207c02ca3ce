//! The NeRF couplings of docs/decisions.md ("NeRF couplings", "Protocols"), each switch shown to do what it says:
//! the offsets get no NeRF gradient with `offset_gradient = false`; the gate is exactly 1 at step 0 of a warm-up
//! and α after it; a density bias opens the gate; softplus has a gradient where ReLU is flat; the depth floor
//! bounds the depth of an empty ray; the control row trains the detector exactly as `naive`; `--init` loads by
//! name and reports the rest; the pretraining rooms are never the evaluated ones.

use std::path::Path;

use go_n3rdet::Tensor;
use go_n3rdet::ablate::{pretrain_data_seed, row_config};
use go_n3rdet::config::{Config, DensityActivation, Fusion};
use go_n3rdet::data::Layout;
use go_n3rdet::data::synth::room::room_key;
use go_n3rdet::data::synth::{SynthOptions, generate};
use go_n3rdet::model::Detector;
use go_n3rdet::model::nerf::render::{volume_render, volume_render_floor};
use go_n3rdet::nn::weights::load_by_name;
use go_n3rdet::nn::{Ctx, ParamStore};
use go_n3rdet::train::checkpoint;
use go_n3rdet::train::trainer::{Length, TrainOptions, train};

fn tiny(edit: impl Fn(&mut Config)) -> Config {
    let mut cfg = Config::load("tiny").unwrap();
    edit(&mut cfg);
    cfg.validate().unwrap();
    cfg
}

/// Backpropagates the sum of the named losses of one training pass and returns the store (with gradients).
fn grads_of(cfg: &Config, seed: u64, losses: &[&str]) -> ParamStore<f64> {
    let (_dir, batch) = crate::common::tiny_scene_batch(cfg, 4);
    let (det, store) = Detector::new::<f64>(cfg, seed);
    let out = det.forward(&Ctx::new(&store, true), &batch);
    let mut it = losses.iter().map(|n| out.loss(n).unwrap().clone());
    let first = it.next().unwrap();
    it.fold(first, |a, l| a.add(&l)).backward();
    store
}

/// The largest |gradient| over the entries whose name starts with `prefix` (0 for none or no gradient).
fn max_grad(store: &ParamStore<f64>, prefix: &str) -> f64 {
    store
        .entries()
        .iter()
        .filter(|e| e.name.starts_with(prefix))
        .filter_map(|e| e.value.grad())
        .flat_map(|g| g.to_vec())
        .fold(0.0, |m, x| m.max(x.abs()))
}

#[test]
fn without_offset_gradient_the_nerf_losses_do_not_reach_peom() {
    let nerf_losses = ["nvs_loss", "depth_loss", "opacity_loss"];
    for on in [true, false] {
        let cfg = tiny(|c| c.nerf.as_mut().unwrap().offset_gradient = on);
        assert_eq!(cfg.volume.fusion, Fusion::Peom);
        let store = grads_of(&cfg, 2, &nerf_losses);
        let peom = max_grad(&store, "volume.");
        if on {
            assert!(peom > 0.0, "the NeRF losses must reach PEOM's offsets");
        } else {
            assert_eq!(peom, 0.0, "no NeRF gradient may reach PEOM");
        }
        // the branch still trains its own MLP and the backbone either way
        assert!(max_grad(&store, "nerf_mlp.") > 0.0);
        assert!(max_grad(&store, "backbone.") > 0.0);
    }
}

#[test]
fn the_gate_is_one_at_step_zero_of_the_warm_up_and_alpha_after_it() {
    let cfg = tiny(|c| c.nerf.as_mut().unwrap().gate_warmup_steps = 4);
    let (det, _) = Detector::new::<f64>(&cfg, 0);
    let nb = det.nerf.as_ref().unwrap();
    let a = Tensor::<f64>::from_f64s(&[0.0, 0.5, 1.0, 0.2], &[4, 1]);
    assert_eq!(nb.gate(&a, Some(0)).to_vec(), [1.0, 1.0, 1.0, 1.0]);
    assert_eq!(nb.gate(&a, Some(2)).to_vec(), [0.5, 0.75, 1.0, 0.6]);
    assert_eq!(nb.gate(&a, Some(4)).to_vec(), a.to_vec());
    assert_eq!(nb.gate(&a, None).to_vec(), a.to_vec());
    // in the model: at step 0 detection sees the volume unscaled, exactly as without opacity scaling
    let (_d, batch) = crate::common::tiny_scene_batch(&cfg, 4);
    let plain = tiny(|c| c.nerf.as_mut().unwrap().opacity_scaling = false);
    let (det0, store0) = Detector::new::<f64>(&plain, 1);
    let (det1, store1) = Detector::new::<f64>(&cfg, 1);
    let o0 = det0.forward(&Ctx::new(&store0, true), &batch);
    let at = |step| {
        det1.forward(&Ctx::new(&store1, true).at_step(step), &batch)
            .loss("cls_loss")
            .unwrap()
            .item()
    };
    assert_eq!(at(0), o0.loss("cls_loss").unwrap().item());
    assert_ne!(at(4), o0.loss("cls_loss").unwrap().item());
    // a trace is the pass of training step 0, so it sees the open gate too
    let arrays = go_n3rdet::interchange::trace_tensors::<f64>(&cfg, 1, &batch).unwrap();
    let traced = arrays.iter().find(|a| a.name == "loss.cls_loss").unwrap();
    assert_eq!(traced.data, [at(0)]);
}

/// Mean opacity and the share of exactly-zero opacities at initialisation.
fn opacity_at_init(cfg: &Config) -> (f64, f64) {
    let (_d, batch) = crate::common::tiny_scene_batch(cfg, 4);
    let (det, store) = Detector::new::<f64>(cfg, 0);
    let out = det.forward(&Ctx::new(&store, true), &batch);
    let a = out
        .intermediates
        .iter()
        .find(|x| x.0 == "nerf.voxel_opacity")
        .unwrap()
        .1
        .to_vec();
    let n = a.len() as f64;
    let open = a.iter().filter(|&&x| x > 0.0).count() as f64;
    (a.iter().sum::<f64>() / n, 1.0 - open / n)
}

#[test]
fn a_density_bias_opens_the_gate_at_initialisation() {
    let closed = opacity_at_init(&tiny(|c| c.nerf.as_mut().unwrap().oom = false));
    let open = opacity_at_init(&tiny(|c| {
        let n = c.nerf.as_mut().unwrap();
        n.oom = false;
        n.density_bias_init = 2.0;
    }));
    let cfg = tiny(|c| c.nerf.as_mut().unwrap().density_bias_init = 2.0);
    let (_, store) = Detector::new::<f64>(&cfg, 0);
    assert_eq!(
        store
            .get("nerf_mlp.mlp.sigma_layer.output_layer.bias")
            .to_vec(),
        [2.0]
    );
    assert!(
        open.0 > closed.0 + 0.2 && open.1 <= closed.1,
        "bias 2: mean {:.3}, zero share {:.3}; bias 0: {:.3}, {:.3}",
        open.0,
        open.1,
        closed.0,
        closed.1
    );
}

#[test]
fn softplus_opacity_has_a_gradient_where_relu_is_flat() {
    // a density bias of -10 puts every voxel in ReLU's flat part: no loss can open a voxel again. (At -50
    // softplus' own gradient, sigmoid(-50), is flushed to zero like every exp below the FTZ threshold.)
    for act in [DensityActivation::Relu, DensityActivation::Softplus] {
        let cfg = tiny(|c| {
            let n = c.nerf.as_mut().unwrap();
            n.density_bias_init = -10.0;
            n.opacity_activation = act;
        });
        let store = grads_of(&cfg, 0, &["cls_loss", "bbox_loss", "opacity_loss"]);
        let g = max_grad(&store, "nerf_mlp.mlp.sigma_layer.output_layer.bias");
        let w = max_grad(&store, "nerf_mlp.mlp.base.");
        match act {
            DensityActivation::Relu => assert_eq!((g, w), (0.0, 0.0)),
            DensityActivation::Softplus => {
                assert!(g > 1e-7 && w > 1e-5 && g.is_finite(), "{g} {w}")
            }
        }
    }
}

#[test]
fn the_depth_floor_bounds_the_depth_of_a_nearly_empty_ray() {
    // one ray of 4 samples with σ = 1e-4 each: Σw ≈ 4e-4
    let z = [1.0, 2.0, 3.0, 4.0];
    let sig = Tensor::<f64>::full(&[1, 4], 1e-4).with_grad();
    let rgb = Tensor::<f64>::full(&[1, 4, 3], 0.5);
    let a = 1.0 - (-1e-4f64).exp();
    let w: Vec<f64> = (0..4).map(|j| a * (1.0 - a + 1e-10f64).powi(j)).collect();
    let (sw, swz) = (
        w.iter().sum::<f64>(),
        w.iter().zip(z).map(|(w, z)| w * z).sum::<f64>(),
    );
    // floor 0 is the reference bit for bit
    let r0 = volume_render_floor(&sig, &rgb, &z, 0.0);
    assert_eq!(
        r0.depth.to_vec(),
        volume_render(&sig, &rgb, &z).depth.to_vec()
    );
    assert!((r0.depth.to_vec()[0] - swz / (sw + 1e-8)).abs() < 1e-12);
    // floor 0.1: Σ w·z / (0.1 + 1e-8), and the depth's gradient in σ is bounded by about z / floor
    let r1 = volume_render_floor(&sig, &rgb, &z, 0.1);
    let d1 = r1.depth.to_vec()[0];
    assert!((d1 - (swz / (0.1 + 1e-8)).max(1.0)).abs() < 1e-12, "{d1}");
    // a ray with Σw above the floor is unchanged
    let dense = Tensor::<f64>::full(&[1, 4], 1.0);
    assert_eq!(
        volume_render_floor(&dense, &rgb, &z, 0.1).depth.to_vec(),
        volume_render(&dense, &rgb, &z).depth.to_vec()
    );
    // the gradient of the unclamped depth Σwz/Σw in σ is ~1/Σw; floored it is ~1/floor
    let g = |floor: f64| {
        let s = Tensor::<f64>::from_f64s(&[1e-4, 1e-4, 1e-4, 5e-3], &[1, 4]).with_grad();
        volume_render_floor(&s, &rgb, &z, floor)
            .depth
            .sum_all()
            .backward();
        s.grad()
            .unwrap()
            .to_vec()
            .iter()
            .fold(0.0f64, |m, x| m.max(x.abs()))
    };
    let (g0, g1) = (g(0.0), g(0.1));
    assert!(g0 > 50.0 && g1 < 50.0, "unfloored {g0}, floored {g1}");
}

fn make_rooms(dir: &Path, scenes: usize, seed: u64) {
    let o = SynthOptions {
        scenes,
        views: 10,
        seed,
        width: 64,
        height: 48,
        layout: Layout::Scannet,
        splits: vec!["train".into()],
    };
    generate(dir, &o, &|_, _| {}).unwrap();
}

fn run_opts(cfg: Config, data: &Path, out: &Path, steps: u64) -> TrainOptions {
    TrainOptions::new(cfg, data, out, Length::Steps(steps), 3)
}

#[test]
fn the_control_row_trains_the_detector_exactly_as_naive() {
    // gate off and losses detached: the NeRF branch touches detection only through the global clipping, which
    // is off here (grad_clip = 0 measures the norm only), so every detection parameter must be bit-identical
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    make_rooms(&data, 2, 7);
    let mut base = tiny(|c| c.train.grad_clip = 0.0);
    base.backbone.frozen_stages = -1;
    base.backbone.norm_eval = false;
    let mut stores = Vec::new();
    for row in ["naive", "nerf-det-detach-no-opacity"] {
        let cfg = row_config(&base, row).unwrap();
        let out = tmp.path().join(row);
        let s = train::<f32>(&run_opts(cfg, &data, &out, 3), &mut |_| {}).unwrap();
        stores.push(checkpoint::load::<f32>(&s.checkpoint).unwrap().store);
    }
    let (naive, control) = (&stores[0], &stores[1]);
    let mut n = 0;
    for e in naive.entries() {
        assert_eq!(
            control.get(&e.name).to_vec(),
            e.value.to_vec(),
            "{} differs between naive and the control row",
            e.name
        );
        n += 1;
    }
    assert!(n > 100);
    assert!(control.contains("nerf_mlp.mlp.sigma_layer.output_layer.weight"));
}

#[test]
fn init_loads_every_tensor_by_name_and_reports_the_rest() {
    let tmp = tempfile::tempdir().unwrap();
    let naive = row_config(&Config::load("tiny").unwrap(), "naive").unwrap();
    let (_, src) = Detector::new::<f32>(&naive, 9);
    let path = tmp.path().join("w.safetensors");
    let opt = go_n3rdet::train::optim::AdamW::new(
        go_n3rdet::train::optim::AdamWConfig::from_train(&naive.train),
        &src,
    );
    let state = go_n3rdet::train::checkpoint::RunState {
        step: 0,
        epoch: 0,
        seed: 9,
        data_rng: go_n3rdet::SeededRng::new(0).state(),
    };
    checkpoint::save(&path, &naive, &src, &opt, &state).unwrap();
    // into the full method: the detector's tensors load, PEOM and the NeRF branch keep their seeded init
    let full = Config::load("tiny").unwrap();
    let (_, mut dst) = Detector::new::<f32>(&full, 1);
    let (_, fresh) = Detector::new::<f32>(&full, 1);
    let r = load_by_name(&mut dst, &path).unwrap();
    assert_eq!(r.loaded, src.entries().len());
    assert!(r.unused.is_empty(), "{:?}", r.unused);
    assert!(!r.missing.is_empty());
    for e in dst.entries() {
        if src.contains(&e.name) {
            assert_eq!(e.value.to_vec(), src.get(&e.name).to_vec(), "{}", e.name);
        } else {
            assert!(r.missing.contains(&e.name), "{}", e.name);
            assert!(
                e.name.starts_with("volume.")
                    || e.name.starts_with("mapping.")
                    || e.name.starts_with("nerf_mlp."),
                "{}",
                e.name
            );
            assert_eq!(e.value.to_vec(), fresh.get(&e.name).to_vec(), "{}", e.name);
        }
    }
    // a model of other widths is refused with the file named
    let mut wide = Config::load("tiny").unwrap();
    wide.fpn.out_channels = 24;
    let (_, mut other) = Detector::new::<f32>(&wide, 1);
    let err = load_by_name(&mut other, &path).unwrap_err().to_string();
    assert!(
        err.contains("w.safetensors") && err.contains("shape"),
        "{err}"
    );
}

#[test]
fn the_pretraining_rooms_are_never_the_evaluated_rooms() {
    for data_seed in 0..4u64 {
        let p = pretrain_data_seed(data_seed);
        assert_ne!(p, data_seed);
        let eval: std::collections::HashSet<u64> =
            (0..200).map(|i| room_key(data_seed, i)).collect();
        assert!(
            (0..200).all(|i| !eval.contains(&room_key(p, i))),
            "data seed {data_seed}: a pretraining room is an evaluated room"
        );
    }
    // and the pictures differ: the first room of each set
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    make_rooms(&a, 1, 0);
    make_rooms(&b, 1, pretrain_data_seed(0));
    let boxes = |d: &Path| {
        let s = go_n3rdet::data::read_split_scenes(d, "train", Layout::Scannet).unwrap();
        format!("{:?}", s[0].boxes)
    };
    assert_ne!(boxes(&a), boxes(&b));
}

#[test]
fn the_finetune_protocol_is_the_references() {
    let mut c = Config::load("small").unwrap();
    c.use_finetune_protocol();
    let t = &c.train;
    assert_eq!(
        (t.lr, t.weight_decay, t.backbone_lr_mult, t.grad_clip),
        (2e-4, 0.01, 0.1, 35.0)
    );
    assert_eq!((c.backbone.frozen_stages, c.backbone.norm_eval), (1, true));
    c.validate().unwrap();
    let r50 = Config::load("go-n3rdet-r50").unwrap();
    assert_eq!(
        (
            r50.train.lr,
            r50.train.backbone_lr_mult,
            r50.backbone.frozen_stages
        ),
        (t.lr, t.backbone_lr_mult, c.backbone.frozen_stages)
    );
}

#[test]
fn rows_set_the_couplings_they_name_whatever_the_base() {
    // a base that already runs the stable couplings: `full` must still be the paper's reading
    let mut base = Config::load("small").unwrap();
    {
        let n = base.nerf.as_mut().unwrap();
        n.offset_gradient = false;
        n.gate_warmup_steps = 7;
        n.density_bias_init = 1.0;
        n.opacity_activation = DensityActivation::Softplus;
        n.depth_weight_floor = 0.2;
    }
    let couplings = |row: &str| {
        let n = row_config(&base, row).unwrap().nerf.unwrap();
        (
            n.offset_gradient,
            n.gate_warmup_steps,
            n.density_bias_init,
            n.opacity_activation,
            n.depth_weight_floor,
        )
    };
    let literal = (true, 0, 0.0, DensityActivation::Relu, 0.0);
    assert_eq!(couplings("full"), literal);
    assert_eq!(couplings("nerf-det"), literal);
    let stable = (
        false,
        go_n3rdet::ablate::GATE_WARMUP,
        0.0,
        DensityActivation::Softplus,
        go_n3rdet::ablate::DEPTH_FLOOR,
    );
    assert_eq!(couplings("full-stable"), stable);
    assert_eq!(couplings("nerf-det-stable"), stable);
    assert!(!couplings("full-no-offset-grad").0);
    assert_eq!(
        couplings("full-gate-warmup").1,
        go_n3rdet::ablate::GATE_WARMUP
    );
    assert_eq!(couplings("full-gate-bias").2, go_n3rdet::ablate::GATE_BIAS);
    let ctl = row_config(&base, "nerf-det-detach-no-opacity")
        .unwrap()
        .nerf
        .unwrap();
    assert!(ctl.detach_features && !ctl.opacity_scaling);
}
