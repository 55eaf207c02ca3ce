//! Golden values from PyTorch for the NeRF branch (`fixtures/torch_nerf/make_fixtures.py`): VanillaNeRF, the
//! projector's bilinear sampling with the masked mean / variance over views (grid_sample, align_corners=True),
//! and raw2outputs, with the same closed-form weights and inputs on both sides. Outputs and gradients must
//! match: f64 within 1e-10, f32 within 1e-4 relative.

use crate::common::{formula, input};

use go_n3rdet::config::Config;
use go_n3rdet::model::nerf::mlp::VanillaNerf;
use go_n3rdet::model::nerf::render::volume_render;
use go_n3rdet::nn::weights::read_safetensors;
use go_n3rdet::nn::{Ctx, ParamStore};
use go_n3rdet::ops::fusion::bilinear_mean_var;
use go_n3rdet::{Float, SeededRng, Tensor};
use std::collections::HashMap;

fn golden() -> HashMap<String, Vec<f64>> {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("fixtures/torch_nerf/golden.safetensors");
    read_safetensors(&p)
        .unwrap()
        .0
        .into_iter()
        .map(|a| (a.name, a.data))
        .collect()
}

fn close(tag: &str, what: &str, got: &[f64], want: &[f64]) {
    assert_eq!(got.len(), want.len(), "{tag} {what}: length");
    let tol = if tag == "f64" { 1e-10 } else { 1e-4 };
    let scale = want.iter().fold(0.0f64, |a, b| a.max(b.abs())).max(1e-3);
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            (g - w).abs() <= tol * scale,
            "{tag} {what}[{i}]: {g} vs torch {w}"
        );
    }
}

fn run<T: Float>(tag: &str, g: &HashMap<String, Vec<f64>>) {
    let get = |k: &str| {
        g.get(&format!("{tag}.{k}"))
            .unwrap_or_else(|| panic!("fixture lacks {tag}.{k}"))
    };
    // the MLP
    let mut cfg = Config::load("tiny").unwrap().nerf.unwrap();
    (
        cfg.net_width,
        cfg.net_depth,
        cfg.net_width_condition,
        cfg.pos_freqs,
        cfg.dir_freqs,
    ) = (16, 4, 8, 10, 4);
    let mut store = ParamStore::<T>::new();
    let mlp = VanillaNerf::new(&mut store, &mut SeededRng::new(0), "nerf_mlp.mlp", 14, &cfg);
    let names: Vec<(String, Vec<usize>)> = store
        .entries()
        .iter()
        .map(|e| (e.name.clone(), e.value.shape().to_vec()))
        .collect();
    for (n, s) in &names {
        let scale = if s.len() == 2 {
            2.0 / (s[1] as f64).sqrt()
        } else {
            0.1
        };
        store
            .set(
                n,
                Tensor::from_f64s(&formula(n, s.iter().product(), scale, 0.0), s),
            )
            .unwrap();
    }
    let x = input::<T>("nerf.x", &[40, 3])
        .mul_scalar(2.5)
        .detach()
        .with_grad();
    let d = input::<T>("nerf.d", &[40, 3]).with_grad();
    let f = input::<T>("nerf.feat", &[40, 14]).with_grad();
    let ctx = Ctx::new(&store, true);
    let (rgb, sigma) = mlp.forward(&ctx, &x, &d, &f);
    rgb.mul(&input("nerf.w_rgb", &[40, 3]))
        .sum_all()
        .add(&sigma.mul(&input("nerf.w_sigma", &[40, 1])).sum_all())
        .backward();
    close(tag, "mlp rgb", &rgb.to_f64_vec(), get("mlp.rgb"));
    close(tag, "mlp sigma", &sigma.to_f64_vec(), get("mlp.sigma"));
    for (n, t) in [("x", &x), ("d", &d), ("feat", &f)] {
        close(
            tag,
            &format!("mlp grad {n}"),
            &t.grad().unwrap().to_f64_vec(),
            get(&format!("mlp.grad.{n}")),
        );
    }
    for (n, s) in names.iter().filter(|(_, s)| s.len() == 2) {
        let _ = s;
        close(
            tag,
            &format!("grad {n}"),
            &store.get(n).grad().unwrap().to_f64_vec(),
            get(&format!("mlp.grad.{n}")),
        );
    }
    // the projector: maps (V, C, H, W) in the fixture, channel-last here
    let maps = input::<T>("proj.maps", &[3, 5, 6, 7]).with_grad();
    let xs = input::<T>("proj.px", &[3, 12]).abs().mul_scalar(6.0);
    let ys = input::<T>("proj.py", &[3, 12]).abs().mul_scalar(5.0);
    let px = Tensor::stack(&[xs, ys], 2).detach().with_grad();
    let valid: Vec<bool> = (0..36).map(|i| i % 4 != 1).collect();
    let (mv, _) = bilinear_mean_var(&maps.permute(&[0, 2, 3, 1]), &px, &valid);
    let (mean, var) = (mv.narrow(1, 0, 5), mv.narrow(1, 5, 5));
    mean.mul(&input("proj.wm", &[12, 5]))
        .sum_all()
        .add(&var.mul(&input("proj.wv", &[12, 5])).sum_all())
        .backward();
    close(tag, "proj mean", &mean.to_f64_vec(), get("proj.mean"));
    close(tag, "proj var", &var.to_f64_vec(), get("proj.var"));
    close(
        tag,
        "proj grad maps",
        &maps.grad().unwrap().to_f64_vec(),
        get("proj.grad.maps"),
    );
    close(
        tag,
        "proj grad px",
        &px.grad().unwrap().to_f64_vec(),
        get("proj.grad.px"),
    );
    // the renderer
    let sig = input::<T>("ren.sigma", &[6, 10])
        .abs()
        .mul_scalar(0.8)
        .detach()
        .with_grad();
    let col = input::<T>("ren.rgb", &[6, 10, 3])
        .sigmoid()
        .detach()
        .with_grad();
    let z = get("ren.z");
    let out = volume_render(&sig, &col, z);
    out.rgb
        .mul(&input("ren.wc", &[6, 3]))
        .sum_all()
        .add(&out.depth.mul(&input("ren.wd", &[6])).sum_all())
        .backward();
    close(tag, "render rgb", &out.rgb.to_f64_vec(), get("ren.rgb"));
    close(
        tag,
        "render depth",
        &out.depth.to_f64_vec(),
        get("ren.depth"),
    );
    close(
        tag,
        "render weights",
        &out.weights.to_f64_vec(),
        get("ren.weights"),
    );
    close(
        tag,
        "render grad sigma",
        &sig.grad().unwrap().to_f64_vec(),
        get("ren.grad.sigma"),
    );
    close(
        tag,
        "render grad rgb",
        &col.grad().unwrap().to_f64_vec(),
        get("ren.grad.rgb"),
    );
}

#[test]
fn nerf_mlp_projector_and_renderer_match_pytorch_f64() {
    run::<f64>("f64", &golden());
}

#[test]
fn nerf_mlp_projector_and_renderer_match_pytorch_f32() {
    run::<f32>("f32", &golden());
}
