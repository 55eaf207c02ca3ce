//! AdamW, parameter groups, global-norm clipping and MultiStepLR against a PyTorch trajectory
//! (`fixtures/torch_optim/make_fixture.py`: torch.optim.AdamW + MultiStepLR + clip_grad_norm_), and the
//! schedule's closed form.

#![allow(clippy::needless_range_loop)]

use std::collections::HashMap;

use go_n3rdet::Tensor;
use go_n3rdet::nn::ParamStore;
use go_n3rdet::nn::weights::read_safetensors;
use go_n3rdet::train::optim::{AdamW, AdamWConfig, clip_grad_norm, multistep_lr};

const NAMES: [&str; 2] = ["backbone.layer.weight", "bbox_head.conv_cls.bias"];

#[test]
fn adamw_with_groups_clipping_and_multistep_matches_torch() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("fixtures/torch_optim/adamw_trajectory.safetensors");
    let (arrays, _) = read_safetensors(&path).unwrap();
    let f: HashMap<String, (Vec<usize>, Vec<f64>)> = arrays
        .into_iter()
        .map(|a| (a.name, (a.shape, a.data)))
        .collect();
    let get = |k: &str| f.get(k).unwrap_or_else(|| panic!("fixture lacks {k}"));
    let mut store = ParamStore::<f64>::new();
    for n in NAMES {
        let (s, d) = get(&format!("init.{n}"));
        store.param(n, Tensor::from_f64s(d, s), true);
    }
    let cfg = AdamWConfig {
        lr: 2e-3,
        betas: (0.9, 0.999),
        eps: 1e-8,
        weight_decay: 0.01,
        lr_mult: vec![("backbone".into(), 0.1)],
    };
    let mut opt = AdamW::new(cfg, &store);
    let norms = &get("grad_norms").1;
    let mut clipped_steps = 0;
    for t in 0..12 {
        for n in NAMES {
            let (s, d) = get(&format!("grad.{t}.{n}"));
            store.get(n).set_grad(Tensor::from_f64s(d, s));
        }
        let norm = clip_grad_norm(&store, 1.5);
        assert!(
            (norm - norms[t]).abs() < 1e-12 * norms[t],
            "step {t}: norm {norm} vs torch {}",
            norms[t]
        );
        clipped_steps += (norm > 1.5) as usize;
        let lr = multistep_lr(2e-3, t / 3, &[2, 3], 0.1);
        let want_lr = get(&format!("lr.{t}")).1[0];
        assert!(
            (lr - want_lr).abs() < 1e-18,
            "step {t}: lr {lr} vs {want_lr}"
        );
        opt.step(&mut store, lr);
        for n in NAMES {
            let want = &get(&format!("after.{t}.{n}")).1;
            let got = store.get(n).to_vec();
            for (i, (g, w)) in got.iter().zip(want).enumerate() {
                assert!(
                    (g - w).abs() <= 1e-13 * w.abs().max(1.0),
                    "step {t} {n}[{i}]: {g} vs torch {w}"
                );
            }
        }
    }
    assert!(
        (3..12).contains(&clipped_steps),
        "the fixture must exercise both clipped and unclipped steps ({clipped_steps})"
    );
}

#[test]
fn the_trajectory_depends_on_every_ingredient() {
    // a wrong decay, a missing group multiplier or a skipped bias correction each move the first step visibly
    let mut store = ParamStore::<f64>::new();
    store.param("backbone.w", Tensor::from_f64s(&[1.0, -2.0], &[2]), true);
    store.param("head.w", Tensor::from_f64s(&[0.5], &[1]), true);
    let cfg = AdamWConfig {
        lr: 0.1,
        betas: (0.9, 0.999),
        eps: 1e-8,
        weight_decay: 0.5,
        lr_mult: vec![("backbone".into(), 0.1)],
    };
    let mut opt = AdamW::new(cfg, &store);
    store
        .get("backbone.w")
        .set_grad(Tensor::from_f64s(&[3.0, -0.5], &[2]));
    store
        .get("head.w")
        .set_grad(Tensor::from_f64s(&[2.0], &[1]));
    opt.step(&mut store, 0.1);
    // step 1: m̂ = g, v̂ = g², so the Adam step is lr·sign(g) (up to eps), after decay p·(1 − lr·wd)
    let lr_b = 0.01;
    let want_b = [
        1.0 * (1.0 - lr_b * 0.5) - lr_b,
        -2.0 * (1.0 - lr_b * 0.5) + lr_b,
    ];
    let got_b = store.get("backbone.w").to_vec();
    for (g, w) in got_b.iter().zip(want_b) {
        assert!((g - w).abs() < 1e-8, "{g} vs {w}");
    }
    let want_h = 0.5 * (1.0 - 0.1 * 0.5) - 0.1;
    assert!((store.get("head.w").to_vec()[0] - want_h).abs() < 1e-8);
    // a parameter without a gradient is left alone
    let before = store.get("head.w").to_vec();
    store.zero_grad();
    store
        .get("backbone.w")
        .set_grad(Tensor::from_f64s(&[1.0, 1.0], &[2]));
    opt.step(&mut store, 0.1);
    assert_eq!(store.get("head.w").to_vec(), before);
}

#[test]
fn multistep_schedule_is_the_reference_table() {
    // docs/reference.md, "Schedule": milestones [8, 11, 13], gamma 0.1 on 2e-4
    let lrs: Vec<f64> = (0..15)
        .map(|e| multistep_lr(2e-4, e, &[8, 11, 13], 0.1))
        .collect();
    for (e, lr) in lrs.iter().enumerate() {
        let want = match e {
            0..=7 => 2e-4,
            8..=10 => 2e-5,
            11..=12 => 2e-6,
            _ => 2e-7,
        };
        assert!(
            (lr - want).abs() < 1e-15 * want.max(1e-3),
            "epoch {e}: {lr}"
        );
    }
}
