//! Golden values from PyTorch (`fixtures/torch_golden/make_fixtures.py`): torchvision ResNet-18 at 1/8 width
//! and at full width, the FPN, the IndoorImVoxelNeck and the head losses, with identical closed-form weights on
//! both sides. Outputs and gradients must match: f32 within 1e-4 relative, f64 within 1e-10.

use go_n3rdet::config::{BackboneConfig, HeadConfig};
use go_n3rdet::model::backbone::ResNet;
use go_n3rdet::model::fpn::Fpn;
use go_n3rdet::model::head::Head;
use go_n3rdet::model::neck3d::Neck3d;
use go_n3rdet::nn::{Ctx, ParamStore};
use go_n3rdet::{Float, SeededRng, Tensor};
use safetensors::SafeTensors;

use crate::common::{formula, input};

/// The same fill rules as `fill` in make_fixtures.py.
fn fill_store<T: Float>(store: &mut ParamStore<T>) {
    let names: Vec<(String, Vec<usize>)> = store
        .entries()
        .iter()
        .map(|e| (e.name.clone(), e.value.shape().to_vec()))
        .collect();
    for (name, shape) in names {
        let last = name.rsplit('.').next().unwrap();
        let n: usize = shape.iter().product();
        let v = if last == "num_batches_tracked" {
            continue;
        } else if shape.len() >= 2 {
            let fan_in: usize = shape[1..].iter().product();
            formula(&name, n, 2.0 / (fan_in as f64).sqrt(), 0.0)
        } else if last == "running_var" {
            formula(&name, n, 0.3, 1.0)
        } else if last == "weight" || last == "scale" {
            formula(&name, n, 0.1, 1.0)
        } else {
            formula(&name, n, 0.1, 0.0)
        };
        store.set(&name, Tensor::from_f64s(&v, &shape)).unwrap();
    }
}

struct Golden {
    bytes: Vec<u8>,
}

impl Golden {
    fn load() -> Self {
        let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("fixtures/torch_golden/golden.safetensors");
        Self {
            bytes: std::fs::read(p).expect("golden file"),
        }
    }
    fn get(&self, name: &str) -> (Vec<usize>, Vec<f64>) {
        let st = SafeTensors::deserialize(&self.bytes).unwrap();
        let t = st
            .tensor(name)
            .unwrap_or_else(|_| panic!("golden tensor {name} missing"));
        let d = t.data();
        let vals: Vec<f64> = match t.dtype() {
            safetensors::Dtype::F32 => d
                .chunks(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()) as f64)
                .collect(),
            safetensors::Dtype::F64 => d
                .chunks(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
                .collect(),
            other => panic!("unexpected dtype {other:?}"),
        };
        (t.shape().to_vec(), vals)
    }
}

fn tol<T: Float>() -> f64 {
    if T::NAME == "f32" { 1e-4 } else { 1e-10 }
}

/// Compares `got` (all or its first values) with the golden tensor, relative to the golden tensor's max.
fn compare<T: Float>(g: &Golden, name: &str, got: &[T], prefix_only: bool) {
    let (shape, want) = g.get(&format!("{}.{name}", T::NAME));
    if !prefix_only {
        assert_eq!(got.len(), shape.iter().product::<usize>(), "{name}: size");
    }
    let scale = want.iter().fold(0.0f64, |a, v| a.max(v.abs())).max(1e-12);
    let err = want
        .iter()
        .zip(got)
        .map(|(w, g)| (w - g.as_f64()).abs())
        .fold(0.0, f64::max);
    assert!(
        err / scale <= tol::<T>(),
        "{} {name}: relative error {:.3e} (max |golden| {scale:.3e})",
        T::NAME,
        err / scale
    );
}

fn grad_of<T: Float>(store: &ParamStore<T>, name: &str) -> Vec<T> {
    store
        .get(name)
        .grad()
        .unwrap_or_else(|| panic!("no grad for {name}"))
        .to_vec()
}

fn resnet_case<T: Float>(g: &Golden, tag: &str, width: f64, shape: &[usize], with_fpn: bool) {
    let mut store = ParamStore::<T>::new();
    let mut rng = SeededRng::new(0);
    let net = ResNet::new(
        &mut store,
        &mut rng,
        "backbone",
        &BackboneConfig {
            depth: 18,
            width,
            frozen_stages: 1,
            norm_eval: true,
            recompute: false,
        },
    );
    let fpn = with_fpn.then(|| Fpn::new(&mut store, &mut rng, "neck", net.out_channels, 16));
    fill_store(&mut store);
    let x = input::<T>("input", shape).with_grad();
    let ctx = Ctx::new(&store, true);
    let feats = net.forward(&ctx, &x);
    let mut loss = Tensor::<T>::zeros(&[]);
    for (i, f) in feats.iter().enumerate() {
        loss = loss.add(
            &f.mul(&input(&format!("proj_c{}", i + 2), f.shape()))
                .sum_all(),
        );
    }
    if let Some(fpn) = &fpn {
        let p2 = fpn.forward_p2(&ctx, &feats);
        compare(g, &format!("{tag}.p2"), p2.data(), false);
        loss = loss.add(&p2.mul(&input("proj_p2", p2.shape())).sum_all());
    }
    loss.backward();
    for (i, f) in feats.iter().enumerate() {
        compare(g, &format!("{tag}.c{}", i + 2), f.data(), false);
    }
    compare(
        g,
        &format!("{tag}.grad.input"),
        x.grad().unwrap().data(),
        false,
    );
    for pn in [
        "layer2.0.conv1.weight",
        "layer3.1.conv2.weight",
        "layer4.0.downsample.0.weight",
        "layer4.1.conv2.weight",
    ] {
        compare(
            g,
            &format!("{tag}.grad.{pn}"),
            &grad_of(&store, &format!("backbone.{pn}")),
            true,
        );
    }
    if with_fpn {
        for pn in [
            "lateral_convs.0.conv.weight",
            "lateral_convs.3.conv.bias",
            "fpn_convs.0.conv.weight",
        ] {
            compare(
                g,
                &format!("{tag}.grad.neck.{pn}"),
                &grad_of(&store, &format!("neck.{pn}")),
                true,
            );
        }
    }
}

fn neck_case<T: Float>(g: &Golden) {
    let mut store = ParamStore::<T>::new();
    let neck = Neck3d::new(&mut store, &mut SeededRng::new(0), "neck_3d", 8, 8);
    fill_store(&mut store);
    let v = input::<T>("volume", &[1, 8, 8, 8, 4]).with_grad();
    let outs = neck.forward(&Ctx::new(&store, true), &v);
    let mut loss = Tensor::<T>::zeros(&[]);
    for (i, o) in outs.iter().enumerate() {
        loss = loss.add(&o.mul(&input(&format!("proj_o{i}"), o.shape())).sum_all());
        compare(g, &format!("neck.o{i}"), o.data(), false);
    }
    loss.backward();
    compare(g, "neck.grad.input", v.grad().unwrap().data(), false);
    for pn in [
        "down_layer_0.0.conv0.conv.weight",
        "down_layer_2.0.downsample.conv.weight",
        "up_block_2.0.weight",
        "up_block_1.3.weight",
        "out_block_1.0.weight",
    ] {
        compare(
            g,
            &format!("neck.grad.{pn}"),
            &grad_of(&store, &format!("neck_3d.{pn}")),
            true,
        );
    }
}

fn head_case<T: Float>(g: &Golden) {
    let cfg = HeadConfig {
        n_classes: 18,
        centerness: true,
        pts_assign_threshold: 27,
        pts_center_threshold: 18,
        nms_pre: 1000,
        score_thr: 0.01,
        iou_thr: 0.25,
    };
    let mut store = ParamStore::<T>::new();
    let head = Head::new(&mut store, &mut SeededRng::new(0), "bbox_head", 8, &cfg);
    fill_store(&mut store);
    let sizes = [[8, 8, 4], [4, 4, 2], [2, 2, 1]];
    let feats: Vec<Tensor<T>> = sizes
        .iter()
        .enumerate()
        .map(|(l, s)| input::<T>(&format!("head_in{l}"), &[1, 8, s[0], s[1], s[2]]).with_grad())
        .collect();
    let ctx = Ctx::new(&store, true);
    let outs = head.forward(&ctx, &feats);
    let counts: Vec<u32> = formula("valid_count", 256, 1.0, 0.0)
        .iter()
        .map(|v| (2.0 * (v + 1.0)).floor().clamp(0.0, 3.0) as u32)
        .collect();
    let gt = [
        ([0.3, 0.1, 0.9], [2.4, 2.2, 1.8], 4),
        ([-0.9, 0.6, 0.6], [0.8, 0.9, 1.0], 2),
        ([1.2, -1.1, 0.7], [1.1, 0.7, 1.2], 0),
    ]
    .map(|(center, size, label)| go_n3rdet::data::GtBox {
        center,
        size,
        label,
    });
    let losses = head.loss(&outs, &counts, [0.1, -0.2, 0.5], [0.5, 0.5, 0.6], &gt);
    let get = |n: &str| losses.iter().find(|(k, _)| k == n).unwrap().1.clone();
    let (cls, cen, bbox) = (get("cls_loss"), get("center_loss"), get("bbox_loss"));
    let (_, np) = g.get(&format!("{}.head.n_pos", T::NAME));
    assert!(np[0] >= 3.0, "the golden case must have positives");
    compare(
        g,
        "head.losses",
        &[cls.item(), cen.item(), bbox.item()],
        false,
    );
    cls.add(&cen).add(&bbox).backward();
    for (l, f) in feats.iter().enumerate() {
        compare(
            g,
            &format!("head.grad.in{l}"),
            f.grad().unwrap().data(),
            false,
        );
    }
    for pn in [
        "conv_reg.weight",
        "conv_cls.bias",
        "conv_center.weight",
        "scales.0.scale",
        "scales.1.scale",
    ] {
        compare(
            g,
            &format!("head.grad.{pn}"),
            &grad_of(&store, &format!("bbox_head.{pn}")),
            true,
        );
    }
}

#[test]
fn tiny_resnet_and_fpn_match_pytorch() {
    let g = Golden::load();
    resnet_case::<f32>(&g, "tiny", 0.125, &[2, 3, 48, 64], true);
    resnet_case::<f64>(&g, "tiny", 0.125, &[2, 3, 48, 64], true);
}

#[test]
fn resnet18_matches_torchvision() {
    let g = Golden::load();
    resnet_case::<f32>(&g, "r18", 1.0, &[1, 3, 64, 64], false);
    resnet_case::<f64>(&g, "r18", 1.0, &[1, 3, 64, 64], false);
}

#[test]
fn neck_matches_pytorch() {
    let g = Golden::load();
    neck_case::<f32>(&g);
    neck_case::<f64>(&g);
}

#[test]
fn head_losses_match_pytorch() {
    let g = Golden::load();
    head_case::<f32>(&g);
    head_case::<f64>(&g);
}
