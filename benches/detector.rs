//! Detection-path step times: `tiny` forward + backward, the `small` configuration's detection path (ResNet-18,
//! 20 views of 160x120, 40x40x16 grid) forward + backward, and its pieces (ResNet-18 on 20x3x120x160, a 64-channel
//! IndoorImVoxelNeck at 40x40x16) to compare with PyTorch (`benches/pytorch_baseline.py`).
//!
//! Run: `cargo bench --bench detector`

use std::time::Duration;

use criterion::{Criterion, criterion_group, criterion_main};
use go_n3rdet::config::{BackboneConfig, Config};
use go_n3rdet::data::pipeline::{ViewBatch, prepare};
use go_n3rdet::data::synth::one_scene;
use go_n3rdet::model::Detector;
use go_n3rdet::model::backbone::ResNet;
use go_n3rdet::model::neck3d::Neck3d;
use go_n3rdet::nn::{Ctx, ParamStore};
use go_n3rdet::{SeededRng, Tensor};

fn batch_for(cfg: &Config, w: usize, h: usize, views: usize) -> (tempfile::TempDir, ViewBatch) {
    let dir = tempfile::tempdir().unwrap();
    let s = one_scene(dir.path(), views, w, h, 0).unwrap();
    let b = prepare(&s, &cfg.data, 0, true).unwrap();
    (dir, b)
}

fn bench_steps(c: &mut Criterion) {
    let mut g = c.benchmark_group("detector");
    g.sample_size(10)
        .warm_up_time(Duration::from_secs(2))
        .measurement_time(Duration::from_secs(10));
    // `small_no_oom`: the same step with OOM off, so OOM's share of a step is the difference
    for (name, w, h, views) in [
        ("tiny", 64, 48, 8),
        ("small", 160, 120, 30),
        ("small_no_oom", 160, 120, 30),
    ] {
        let mut cfg = Config::load(name.trim_end_matches("_no_oom")).unwrap();
        if name.ends_with("_no_oom") {
            cfg.nerf.as_mut().unwrap().oom = false;
        }
        let (_d, batch) = batch_for(&cfg, w, h, views);
        let (det, store) = Detector::new::<f32>(&cfg, 0);
        g.bench_function(format!("{name}_fwd_bwd"), |b| {
            b.iter(|| {
                let ctx = Ctx::new(&store, true);
                det.forward(&ctx, &batch).total_loss().backward();
                store.zero_grad();
            })
        });
    }
    // the pieces PyTorch was timed on
    let mut store = ParamStore::<f32>::new();
    let mut rng = SeededRng::new(0);
    let r18 = ResNet::new(
        &mut store,
        &mut rng,
        "backbone",
        &BackboneConfig {
            depth: 18,
            width: 1.0,
            frozen_stages: 1,
            norm_eval: true,
            recompute: false,
        },
    );
    let neck = Neck3d::new(&mut store, &mut rng, "neck_3d", 64, 64);
    let imgs = Tensor::<f32>::rand_uniform(&[20, 3, 120, 160], -1.0, 1.0, &mut rng);
    g.bench_function("resnet18_fwd_bwd_20x3x120x160", |b| {
        b.iter(|| {
            let ctx = Ctx::new(&store, true);
            let f = r18.forward(&ctx, &imgs);
            f.iter()
                .fold(Tensor::zeros(&[]), |a: Tensor<f32>, t| a.add(&t.mean_all()))
                .backward();
            store.zero_grad();
        })
    });
    let vol = Tensor::<f32>::rand_uniform(&[1, 64, 40, 40, 16], -1.0, 1.0, &mut rng).with_grad();
    g.bench_function("neck3d_64ch_fwd_bwd_40x40x16", |b| {
        b.iter(|| {
            let ctx = Ctx::new(&store, true);
            let o = neck.forward(&ctx, &vol);
            o.iter()
                .fold(Tensor::zeros(&[]), |a: Tensor<f32>, t| a.add(&t.mean_all()))
                .backward();
            store.zero_grad();
            vol.zero_grad();
        })
    });
    g.finish();
}

criterion_group!(benches, bench_steps);
criterion_main!(benches);
