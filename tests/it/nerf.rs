//! The NeRF branch against closed forms and brute force: volume rendering of a constant density and of an
//! opaque slab, the inverse-CDF sampler's distribution, kNN over the bucket grid, OOM's combination by hand,
//! the NeRF MLP's shapes and names, and the whole branch inside the `tiny` detector.

#![allow(clippy::needless_range_loop)]

use go_n3rdet::config::Config;
use go_n3rdet::model::Detector;
use go_n3rdet::model::nerf::RayTargets;
use go_n3rdet::model::nerf::dis::{
    BucketGrid, inverse_cdf, knn_mean_distance_brute, mix_densities,
};
use go_n3rdet::model::nerf::oom_combine;
use go_n3rdet::model::nerf::render::{stratified_depths, volume_render};
use go_n3rdet::nn::Ctx;
use go_n3rdet::{SeededRng, Tensor};

#[test]
fn constant_density_renders_the_closed_form() {
    let (s, sigma, col) = (12, 0.3, [0.2, 0.5, 0.9]);
    let z: Vec<f64> = (0..s).map(|j| 1.0 + 0.25 * j as f64).collect();
    let sig = Tensor::<f64>::full(&[1, s], sigma);
    let rgb = Tensor::<f64>::from_f64s(&(0..s).flat_map(|_| col).collect::<Vec<_>>(), &[1, s, 3]);
    let out = volume_render(&sig, &rgb, &z);
    // α = 1 − e^−σ, T_j = (e^−σ + 1e−10)^j, w_j = α T_j
    let a = 1.0 - (-sigma).exp();
    let t = (-sigma).exp() + 1e-10;
    let w: Vec<f64> = (0..s).map(|j| a * t.powi(j as i32)).collect();
    let wsum: f64 = w.iter().sum();
    for c in 0..3 {
        assert!((out.rgb.at(&[0, c]) - col[c] * wsum).abs() < 1e-12);
    }
    // Σw = 1 − T_S (geometric series)
    assert!((wsum - (1.0 - t.powi(s as i32)) * a / (1.0 - t)).abs() < 1e-12);
    let depth = w.iter().zip(&z).map(|(w, z)| w * z).sum::<f64>() / (wsum + 1e-8);
    assert!((out.depth.at(&[0]) - depth).abs() < 1e-12);
    for j in 0..s {
        assert!((out.weights.at(&[0, j]) - w[j]).abs() < 1e-14);
    }
}

#[test]
fn an_opaque_slab_renders_its_depth_and_colour() {
    let s = 64;
    let z: Vec<f64> = (0..s).map(|j| 0.2 + 7.8 * j as f64 / 63.0).collect();
    let slab = 3.1; // metres
    let sig: Vec<f64> = z
        .iter()
        .map(|&d| if d >= slab { 60.0 } else { 0.0 })
        .collect();
    let first = z.iter().position(|&d| d >= slab).unwrap();
    let rgb: Vec<f64> = (0..s)
        .flat_map(|j| {
            if j >= first {
                [0.1, 0.8, 0.3]
            } else {
                [1.0, 0.0, 0.0]
            }
        })
        .collect();
    let out = volume_render(
        &Tensor::<f64>::from_f64s(&sig, &[1, s]),
        &Tensor::from_f64s(&rgb, &[1, s, 3]),
        &z,
    );
    assert!(
        (out.depth.at(&[0]) - z[first]).abs() < 1e-7,
        "{}",
        out.depth.at(&[0])
    );
    assert!((out.rgb.at(&[0, 1]) - 0.8).abs() < 1e-8 && out.rgb.at(&[0, 0]) < 0.1 + 1e-8);
}

#[test]
fn stratified_depths_stay_in_their_strata() {
    let mut rng = SeededRng::new(1);
    let z = stratified_depths(50, 8, 0.2, 8.0, Some(&mut rng));
    let exact = stratified_depths(1, 8, 0.2, 8.0, None);
    for r in 0..50 {
        for j in 0..8 {
            let lo = if j == 0 {
                0.2
            } else {
                0.5 * (exact[j - 1] + exact[j])
            };
            let hi = if j == 7 {
                8.0
            } else {
                0.5 * (exact[j] + exact[j + 1])
            };
            let v = z[r * 8 + j];
            assert!(v >= lo && v <= hi, "{v} outside [{lo}, {hi}]");
        }
    }
    assert!((exact[0] - 0.2).abs() < 1e-15 && (exact[7] - 8.0).abs() < 1e-15);
}

#[test]
fn inverse_cdf_samples_follow_the_weights() {
    // one ray of 6 samples with known weights; the bins are [z_0..z_5, z_5], so bin k spans [z_k, z_k+1] and the
    // last bin is empty: its weight's mass sits at z_5
    let z = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
    let w = [0.1, 0.4, 0.0, 0.3, 0.2, 0.0];
    let n = 40_000;
    let mut rng = SeededRng::new(7);
    let u: Vec<f64> = (0..n).map(|_| rng.uniform()).collect();
    let zs = inverse_cdf(&z, &w, 6, n, Some(&u));
    assert!(zs.windows(2).all(|p| p[0] <= p[1]), "sorted");
    let mut hist = [0usize; 5];
    for &v in &zs {
        hist[((v - 1.0).floor() as usize).min(4)] += 1;
    }
    let total: f64 = w.iter().sum::<f64>() + 1e-5;
    for k in 0..5 {
        let p = w[k] / total;
        let got = hist[k] as f64 / n as f64;
        // 5 standard deviations of a binomial proportion
        let sd = (p * (1.0 - p) / n as f64).sqrt();
        assert!((got - p).abs() <= 5.0 * sd + 1e-4, "bin {k}: {got} vs {p}");
    }
    // inside a bin the samples are uniform (piecewise-linear CDF): the mean of bin 1's samples is its middle
    let in1: Vec<f64> = zs
        .iter()
        .copied()
        .filter(|&v| (2.0..3.0).contains(&v))
        .collect();
    let mean = in1.iter().sum::<f64>() / in1.len() as f64;
    assert!((mean - 2.5).abs() < 0.01, "{mean}");
    // deterministic linspace at test time
    let a = inverse_cdf(&z, &w, 6, 16, None);
    assert_eq!(a, inverse_cdf(&z, &w, 6, 16, None));
}

#[test]
fn bucket_grid_knn_equals_brute_force() {
    let mut rng = SeededRng::new(11);
    for trial in 0..4 {
        let m = [1, 7, 300, 2000][trial];
        let pts: Vec<[f64; 3]> = (0..m)
            .map(|_| {
                [
                    rng.uniform_range(-3.0, 3.0),
                    rng.uniform_range(-2.0, 3.0),
                    rng.uniform_range(0.0, 2.5),
                ]
            })
            .collect();
        let grid = BucketGrid::new(&pts, [0.1, 0.25, 0.7, 2.0][trial]);
        for q in 0..200 {
            // queries inside, near and far outside the points' box
            let s = if q % 3 == 0 { 8.0 } else { 1.0 };
            let p = [
                rng.uniform_range(-4.0, 4.0) * s,
                rng.uniform_range(-3.0, 4.0) * s,
                rng.uniform_range(-1.0, 3.0),
            ];
            for k in [1, 3, 8] {
                let a = grid.knn_mean_distance(&p, k);
                let b = knn_mean_distance_brute(&pts, &p, k);
                assert!((a - b).abs() < 1e-12, "m {m} k {k}: {a} vs {b}");
            }
        }
    }
}

#[test]
fn density_mixture_normalises_each_ray() {
    let m = [1.0, 3.0, 0.0, 2.0, 2.0, 0.0];
    let v = [5.0, 5.0, 10.0, 1.0, 0.0, 1.0];
    let w = mix_densities(&m, &v, 3, 0.5, 0.5);
    for r in 0..2 {
        let sum: f64 = w[r * 3..r * 3 + 3].iter().sum();
        assert!((sum - 1.0).abs() < 1e-5, "{sum}");
    }
    assert!((w[0] - (0.5 * 1.0 / (4.0 + 1e-5) + 0.5 * 5.0 / (20.0 + 1e-5))).abs() < 1e-15);
}

#[test]
fn oom_with_one_view_and_with_two_views_by_hand() {
    // voxel 0: one view; voxel 1: two views at distances 1 and 3; voxel 2: none
    let a = Tensor::<f64>::from_f64s(&[0.7, 0.2, 0.6], &[3, 1]);
    let d = Tensor::<f64>::from_f64s(&[2.0, 1.0, 3.0], &[3, 1]);
    let (weighted, loss) = oom_combine(&a, &[0, 1, 1], &d, 3);
    assert!((weighted.at(&[0, 0]) - 0.7).abs() < 1e-15);
    let (w1, w2) = (1.0 / (1.0 + 1e-5), 1.0 / (3.0 + 1e-5));
    assert!((weighted.at(&[1, 0]) - (w1 * 0.2 + w2 * 0.6) / (w1 + w2)).abs() < 1e-15);
    assert_eq!(weighted.at(&[2, 0]), 0.0);
    // Eq. 19: voxel 0 contributes 0, voxel 1 (0.2−0.4)² + (0.6−0.4)², averaged over the 2 voxels with views
    assert!((loss.item() - 0.08 / 2.0).abs() < 1e-15);
    let (_, single) = oom_combine(&a.narrow(0, 0, 1), &[0], &d.narrow(0, 0, 1), 1);
    assert_eq!(single.item(), 0.0);
}

#[test]
fn the_nerf_mlp_has_the_reference_shapes_and_names() {
    let cfg = Config::load("tiny").unwrap();
    let (_, store) = Detector::new::<f32>(&cfg, 0);
    let nf = cfg.nerf.as_ref().unwrap();
    let fdim = 2 * (3 + nf.mapping_channels);
    let shape = |n: &str| store.get(n).shape().to_vec();
    assert_eq!(
        shape("mapping.weight"),
        [nf.mapping_channels, cfg.fpn.out_channels]
    );
    assert_eq!(
        shape("nerf_mlp.mlp.base.hidden_layers.0.weight"),
        [nf.net_width, 63 + fdim]
    );
    assert_eq!(
        shape("nerf_mlp.mlp.base.hidden_layers.3.weight"),
        [nf.net_width, nf.net_width]
    );
    assert_eq!(
        shape("nerf_mlp.mlp.sigma_layer.output_layer.weight"),
        [1, nf.net_width + 63 + fdim]
    );
    assert_eq!(
        shape("nerf_mlp.mlp.bottleneck_layer.output_layer.weight"),
        [nf.net_width, nf.net_width + 63 + fdim]
    );
    assert_eq!(
        shape("nerf_mlp.mlp.rgb_layer.hidden_layers.0.weight"),
        [nf.net_width_condition, nf.net_width + 27]
    );
    assert_eq!(
        shape("nerf_mlp.mlp.rgb_layer.output_layer.weight"),
        [3, nf.net_width_condition]
    );
    // xavier weights, zero biases
    assert!(
        store
            .get("nerf_mlp.mlp.sigma_layer.output_layer.bias")
            .to_vec()
            .iter()
            .all(|&b| b == 0.0)
    );
    let w = store
        .get("nerf_mlp.mlp.base.hidden_layers.1.weight")
        .to_vec();
    let bound = (6.0 / (2.0 * nf.net_width as f64)).sqrt() as f32;
    assert!(w.iter().all(|x| x.abs() <= bound) && w.iter().any(|x| x.abs() > 0.5 * bound));
}

fn tiny_nerf(
    cfg_edit: impl Fn(&mut Config),
) -> (
    Config,
    tempfile::TempDir,
    go_n3rdet::data::pipeline::ViewBatch,
) {
    let mut cfg = Config::load("tiny").unwrap();
    cfg_edit(&mut cfg);
    let (dir, batch) = crate::common::tiny_scene_batch(&cfg, 4);
    (cfg, dir, batch)
}

#[test]
fn the_tiny_detector_has_every_nerf_loss_and_oom_with_one_view_is_consistent() {
    let (cfg, _d, batch) = tiny_nerf(|_| {});
    let (det, store) = Detector::new::<f64>(&cfg, 0);
    let out = det.forward(&Ctx::new(&store, true), &batch);
    let names: Vec<&str> = out.losses.iter().map(|l| l.0.as_str()).collect();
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
    for (n, l) in &out.losses {
        assert!(l.item().is_finite() && l.item() >= 0.0, "{n}");
    }
    assert!(
        out.loss("nvs_loss").unwrap().item() > 0.0 && out.loss("depth_loss").unwrap().item() > 0.0
    );
    // with K = 1 view per voxel the consistency loss is exactly zero
    let (cfg1, _d1, batch1) = tiny_nerf(|c| c.nerf.as_mut().unwrap().oom_views = 1);
    let (det1, store1) = Detector::new::<f64>(&cfg1, 0);
    let o1 = det1.forward(&Ctx::new(&store1, true), &batch1);
    assert_eq!(o1.loss("opacity_loss").unwrap().item(), 0.0);
    let op = &o1
        .intermediates
        .iter()
        .find(|x| x.0 == "nerf.voxel_opacity")
        .unwrap()
        .1;
    assert!(op.to_vec().iter().all(|&a| (0.0..1.0).contains(&a)));
    assert!(op.to_vec().iter().any(|&a| a > 0.0));
}

#[test]
fn whole_tiny_loss_with_the_nerf_branch_matches_finite_differences() {
    // uniform samples: DIS's sample depths are a stop-gradient function of the parameters (as in the reference),
    // so the loss is only piecewise smooth in them; the DIS render is checked with its depths fixed below. PEOM's
    // view selection, the validity masks and the ReLU density make the loss piecewise smooth: elements within
    // eps of a kink or jump (where steps eps and eps/2 disagree, or only a step of eps/10 agrees) are skipped.
    // Four initialisations, at most 12 of each one's 42 elements: how many lie that close to a kink varies a lot
    // with the weights (2 to 12 here). With OOM on, this check found that the inverse-distance weights used
    // to ignore the distances' dependence on the PEOM offsets.
    for seed in 0..4 {
        whole_tiny_nerf_gradcheck(seed);
    }
}

fn whole_tiny_nerf_gradcheck(seed: u64) {
    use go_n3rdet::autograd::gradcheck::{GradcheckOpts, gradcheck};
    let (cfg, _d, batch) = tiny_nerf(|c| {
        c.data.n_images = 3;
        c.nerf.as_mut().unwrap().sampler = go_n3rdet::config::Sampler::Uniform;
        c.nerf.as_mut().unwrap().n_rays = 12;
        c.nerf.as_mut().unwrap().n_uniform = 8;
    });
    let (det, mut store) = Detector::new::<f64>(&cfg, seed);
    let w2 = Tensor::<f64>::randn(
        &[2, cfg.volume.offset_hidden],
        0.0,
        0.05,
        &mut SeededRng::new(3),
    );
    store.set("volume.peom.offset_mlp.2.weight", w2).unwrap();
    let names = [
        "backbone.layer3.0.conv1.weight",
        "neck.fpn_convs.0.conv.weight",
        "volume.peom.offset_mlp.0.weight",
        "volume.peom.offset_mlp.2.weight",
        "mapping.weight",
        "mapping.bias",
        "nerf_mlp.mlp.base.hidden_layers.0.weight",
        "nerf_mlp.mlp.base.hidden_layers.3.bias",
        "nerf_mlp.mlp.sigma_layer.output_layer.weight",
        "nerf_mlp.mlp.bottleneck_layer.output_layer.weight",
        "nerf_mlp.mlp.rgb_layer.hidden_layers.0.weight",
        "nerf_mlp.mlp.rgb_layer.output_layer.bias",
        "neck_3d.out_block_0.0.weight",
        "bbox_head.conv_cls.weight",
    ];
    let names: Vec<&str> = names.into_iter().filter(|n| store.contains(n)).collect();
    let inputs: Vec<Tensor<f64>> = names.iter().map(|n| store.get(n).detach()).collect();
    let f = |xs: &[Tensor<f64>]| {
        let mut s = store.clone();
        for (n, x) in names.iter().zip(xs) {
            s.set_tracked(n, x.clone());
        }
        det.forward(&Ctx::new(&s, true), &batch).total_loss()
    };
    let opts = GradcheckOpts {
        eps: 1e-6,
        atol: 1e-8,
        rtol: 1e-4,
        seed: 1,
        max_elems: 3,
        max_discontinuities: 12,
    };
    match gradcheck(f, &inputs, opts) {
        Err(e) => panic!("seed {seed}: {} ({}): {e}", names[e.input], e.input),
        Ok(skipped) => eprintln!(
            "seed {seed}: skipped {skipped} of {} elements at discontinuities",
            3 * names.len()
        ),
    }
}

#[test]
fn dis_render_with_fixed_depths_matches_finite_differences() {
    use go_n3rdet::autograd::gradcheck::{GradcheckOpts, gradcheck};
    let (cfg, _d, batch) = tiny_nerf(|c| c.nerf.as_mut().unwrap().n_rays = 10);
    let (det, store) = Detector::new::<f64>(&cfg, 0);
    let nb = det.nerf.as_ref().unwrap();
    let ctx = Ctx::new(&store, true);
    let p2 = det.features(&ctx, &batch).detach();
    let maps = nb.source_maps(&ctx, &p2, &batch);
    let tr = &batch.targets[0];
    let idx: Vec<usize> = (0..tr.depth.len())
        .filter(|&i| tr.depth[i] > 0.0)
        .step_by(7)
        .take(10)
        .collect();
    let rays: Vec<([f64; 3], [f64; 3])> = idx
        .iter()
        .map(|&i| (tr.origin.map(|x| x as f64), tr.dirs[i].map(|x| x as f64)))
        .collect();
    let gt_rgb: Vec<f64> = idx
        .iter()
        .flat_map(|&i| tr.rgb[i].map(|x| x as f64))
        .collect();
    let gt_d: Vec<f64> = idx.iter().map(|&i| tr.depth[i] as f64).collect();
    let voxels = line_of_voxels();
    let z = nb.sample_depths(
        &ctx,
        &maps,
        &batch,
        &voxels,
        &rays,
        Some(&mut SeededRng::new(2)),
    );
    assert_eq!(
        z.len(),
        10 * 32,
        "union of 16 uniform and 16 importance samples"
    );
    let f = |xs: &[Tensor<f64>]| {
        let mut s = store.clone();
        s.set_tracked("nerf_mlp.mlp.base.hidden_layers.1.weight", xs[0].clone());
        s.set_tracked("mapping.weight", xs[1].clone());
        let c = Ctx::new(&s, true);
        let m = nb.source_maps(&c, &p2, &batch);
        let o = nb.render_at(
            &c,
            &m,
            &batch,
            &rays,
            &z,
            RayTargets {
                rgb: &gt_rgb,
                depth: &gt_d,
            },
        );
        o.rgb_loss.add(&o.depth_loss)
    };
    let inputs = vec![
        store
            .get("nerf_mlp.mlp.base.hidden_layers.1.weight")
            .detach(),
        store.get("mapping.weight").detach(),
    ];
    let opts = GradcheckOpts {
        eps: 1e-6,
        atol: 1e-8,
        rtol: 1e-4,
        seed: 2,
        max_elems: 6,
        max_discontinuities: 0,
    };
    gradcheck(f, &inputs, opts).unwrap();
}

/// 60 seen-voxel positions on a line through the tiny scene (DIS's voxel-proximity term).
fn line_of_voxels() -> Vec<[f64; 3]> {
    (0..60)
        .map(|i| [0.1 * i as f64 - 3.0, 0.05 * i as f64 - 1.0, 1.0])
        .collect()
}

/// The sample depths of one sampler setting for fixed rays, voxels and rng seed.
fn depths_with(edit: impl Fn(&mut go_n3rdet::config::NerfConfig)) -> (Vec<f64>, usize) {
    let (cfg, _d, batch) = tiny_nerf(|c| edit(c.nerf.as_mut().unwrap()));
    let (det, store) = Detector::new::<f64>(&cfg, 0);
    let nb = det.nerf.as_ref().unwrap();
    let ctx = Ctx::new(&store, true);
    let p2 = det.features(&ctx, &batch).detach();
    let maps = nb.source_maps(&ctx, &p2, &batch);
    let tr = &batch.targets[0];
    let rays: Vec<([f64; 3], [f64; 3])> = (0..tr.depth.len())
        .filter(|&i| tr.depth[i] > 0.0)
        .step_by(5)
        .take(8)
        .map(|i| (tr.origin.map(|x| x as f64), tr.dirs[i].map(|x| x as f64)))
        .collect();
    let voxels = line_of_voxels();
    let z = nb.sample_depths(
        &ctx,
        &maps,
        &batch,
        &voxels,
        &rays,
        Some(&mut SeededRng::new(9)),
    );
    (z, rays.len())
}

#[test]
fn dis_importance_renders_exactly_the_importance_half_of_the_union() {
    use go_n3rdet::config::{RenderFrom, Sampler};
    // the paper presets' "DIS 128" renders the DIS samples alone
    let paper = Config::load("go-n3rdet-r50").unwrap();
    assert_eq!(paper.nerf.unwrap().render_from, RenderFrom::Importance);
    let (uniform, r) = depths_with(|n| n.sampler = Sampler::Uniform);
    let (importance, _) = depths_with(|n| n.render_from = RenderFrom::Importance);
    let (union, _) = depths_with(|n| n.render_from = RenderFrom::Union);
    let (nu, ni) = (16, 16); // tiny's counts
    assert_eq!(uniform.len(), r * nu);
    assert_eq!(
        importance.len(),
        r * ni,
        "importance-only renders n_importance per ray"
    );
    let tiny = Config::load("tiny").unwrap().nerf.unwrap();
    for ray in 0..r {
        let zi = &importance[ray * ni..(ray + 1) * ni];
        assert!(zi.windows(2).all(|w| w[0] <= w[1]), "sorted");
        assert!(zi.iter().all(|&z| z >= tiny.near && z <= tiny.far));
        // the same stream draws the same uniform and importance depths in both modes: the union is their merge
        let mut merged: Vec<f64> = uniform[ray * nu..(ray + 1) * nu]
            .iter()
            .chain(zi)
            .copied()
            .collect();
        merged.sort_by(f64::total_cmp);
        assert_eq!(merged, union[ray * (nu + ni)..(ray + 1) * (nu + ni)]);
    }
    // DIS moves samples: the importance depths are not the uniform ones
    assert!(importance.iter().zip(&uniform).any(|(a, b)| a != b));
    // and the whole training step renders from them with finite, positive losses
    let (cfg, _d, batch) =
        tiny_nerf(|c| c.nerf.as_mut().unwrap().render_from = RenderFrom::Importance);
    let (det, store) = Detector::new::<f64>(&cfg, 0);
    let out = det.forward(&Ctx::new(&store, true), &batch);
    let nvs = out.loss("nvs_loss").unwrap().item();
    assert!(nvs.is_finite() && nvs > 0.0);
    let rays = out
        .intermediates
        .iter()
        .find(|x| x.0 == "nerf.ray_rgb")
        .unwrap();
    assert_eq!(rays.1.dim(0), cfg.nerf.as_ref().unwrap().n_rays);
}

#[test]
fn without_opacity_scaling_detection_sees_exactly_the_volume_without_the_nerf_branch() {
    // the NeRF branch is registered last and PEOM draws from its own stream, so both models share every
    // detection parameter; without opacity scaling the detection losses must then be bit-identical, and
    // with it they must differ (the opacity reaches the neck)
    let (plain_cfg, _d0, batch) = tiny_nerf(|c| c.nerf = None);
    let (det0, store0) = Detector::new::<f64>(&plain_cfg, 3);
    let o0 = det0.forward(&Ctx::new(&store0, true), &batch);
    for scaling in [false, true] {
        let (cfg, _d, b) = tiny_nerf(|c| c.nerf.as_mut().unwrap().opacity_scaling = scaling);
        let (det, store) = Detector::new::<f64>(&cfg, 3);
        for e in store0.entries() {
            assert_eq!(store.get(&e.name).to_vec(), e.value.to_vec(), "{}", e.name);
        }
        let o = det.forward(&Ctx::new(&store, true), &b);
        for name in ["cls_loss", "bbox_loss"] {
            let (a, c) = (o.loss(name).unwrap().item(), o0.loss(name).unwrap().item());
            if scaling {
                assert_ne!(
                    a, c,
                    "{name}: opacity scaling must change the detection loss"
                );
            } else {
                assert_eq!(a, c, "{name}");
            }
        }
        // the NeRF losses are there either way
        assert!(o.loss("nvs_loss").unwrap().item() > 0.0);
    }
}
