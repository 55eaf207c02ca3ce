//! NeRF rendering forward + backward: 512 rays x 64 samples over 20 source views (160x120 colours, 32 mapped
//! feature channels at 40x30), with the paper-width MLP (256, colour head 128): projection, the fused
//! multi-view sampling and mean / variance, the MLP, volume rendering and the losses. The PyTorch
//! figure for this render on this machine is about 1.15 s (2 threads).
//!
//! Run: `cargo bench --bench nerf`

use go_n3rdet::model::nerf::RayTargets;
use std::time::Duration;

use criterion::{Criterion, criterion_group, criterion_main};
use go_n3rdet::config::{Config, Sampler};
use go_n3rdet::data::pipeline::prepare;
use go_n3rdet::data::synth::one_scene;
use go_n3rdet::model::Detector;
use go_n3rdet::nn::Ctx;

/// Large freed buffers are reused instead of being returned to the system (`kernels::alloc`).
#[global_allocator]
static GLOBAL: go_n3rdet::kernels::alloc::RecyclingAllocator =
    go_n3rdet::kernels::alloc::RecyclingAllocator;

fn bench_render(c: &mut Criterion) {
    let mut cfg = Config::load("small").unwrap();
    {
        let nf = cfg.nerf.as_mut().unwrap();
        (nf.mapping_channels, nf.net_width, nf.net_width_condition) = (32, 256, 128);
        (nf.sampler, nf.n_uniform, nf.n_rays) = (Sampler::Uniform, 64, 512);
    }
    let dir = tempfile::tempdir().unwrap();
    let s = one_scene(dir.path(), 30, 160, 120, 0).unwrap();
    let batch = prepare(&s, &cfg.data, 0, true).unwrap();
    assert_eq!(batch.cameras.len(), 20);
    let (det, store) = Detector::new::<f32>(&cfg, 0);
    let nb = det.nerf.as_ref().unwrap();
    let ctx = Ctx::new(&store, true);
    let p2 = go_n3rdet::no_grad(|| det.features(&ctx, &batch)).with_grad();
    let tr = &batch.targets[0];
    let rays: Vec<([f64; 3], [f64; 3])> = (0..512)
        .map(|i| {
            (
                tr.origin.map(|x| x as f64),
                tr.dirs[(i * 7) % tr.dirs.len()].map(|x| x as f64),
            )
        })
        .collect();
    let gt_rgb: Vec<f64> = (0..512)
        .flat_map(|i| tr.rgb[(i * 7) % tr.rgb.len()].map(|x| x as f64))
        .collect();
    let gt_d: Vec<f64> = (0..512)
        .map(|i| tr.depth[(i * 7) % tr.depth.len()] as f64)
        .collect();
    let z = go_n3rdet::model::nerf::render::stratified_depths(512, 64, 0.2, 8.0, None);
    let mut g = c.benchmark_group("nerf");
    g.sample_size(10)
        .warm_up_time(Duration::from_secs(2))
        .measurement_time(Duration::from_secs(10));
    g.bench_function("render_512x64_20views_fwd_bwd", |b| {
        b.iter(|| {
            let ctx = Ctx::new(&store, true);
            let maps = nb.source_maps(&ctx, &p2, &batch);
            let o = nb.render_at(
                &ctx,
                &maps,
                &batch,
                &rays,
                &z,
                RayTargets {
                    rgb: &gt_rgb,
                    depth: &gt_d,
                },
            );
            o.rgb_loss.add(&o.depth_loss).backward();
            store.zero_grad();
        })
    });
    // the voxel opacity of `small` (32x32x12 voxels, 20 views) with the multi-view density (OOM off) and with
    // OOM's per-view opacities of the 3 nearest views, forward + backward: OOM's cost is the difference
    for oom in [false, true] {
        let mut cfg = Config::load("small").unwrap();
        cfg.nerf.as_mut().unwrap().oom = oom;
        let (det, store) = Detector::new::<f32>(&cfg, 0);
        let nb = det.nerf.as_ref().unwrap();
        let ctx = Ctx::new(&store, true);
        let feat = go_n3rdet::no_grad(|| det.features(&ctx, &batch)).with_grad();
        g.bench_function(
            format!(
                "voxel_opacity_small_{}_fwd_bwd",
                if oom { "oom" } else { "multi_view" }
            ),
            |b| {
                b.iter(|| {
                    let ctx = Ctx::new(&store, true);
                    let vol = det.volume(&ctx, &feat, &batch);
                    let maps = nb.source_maps(&ctx, &feat, &batch);
                    let op = nb.voxel_opacity(&ctx, &maps, &vol, &batch);
                    let loss = op.opacity.sum_all();
                    match op.consistency {
                        Some(c) => loss.add(&c),
                        None => loss,
                    }
                    .backward();
                    store.zero_grad();
                })
            },
        );
    }
    g.finish();
}

criterion_group!(benches, bench_render);
criterion_main!(benches);
