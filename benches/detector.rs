//! Detection-path step times: `tiny` forward + backward, the `small` configuration's detection path (ResNet-18,
//! 20 views of 160x120, 40x40x16 grid) forward + backward, and its pieces (ResNet-18 on 20x3x120x160, a 64-channel
//! IndoorImVoxelNeck at 40x40x16) and the paper presets' pieces (ResNet-50 on 8x3x360x480, a 256 -> 128 neck at
//! 40x40x16), to compare with PyTorch (`benches/pytorch_baseline.py --compare` prints the table).
//!
//! `train_step_small` and `train_step_r50_reduced` time a whole training step (forward, backward, clipping,
//! AdamW) against the PyTorch port (`interop/pytorch/bench_step.py --compare` prints the table).
//!
//! Run: `cargo bench --bench detector`, or one piece: `cargo bench --bench detector -- resnet50`. With
//! `GO_N3RDET_OP_PROFILE=1` each bench first prints its wall time per op (`autograd::profile`).

use std::cell::OnceCell;
use std::time::Duration;

use criterion::{Criterion, criterion_group, criterion_main};
use go_n3rdet::autograd::profile;
use go_n3rdet::config::{BackboneConfig, Config};
use go_n3rdet::data::pipeline::{ViewBatch, prepare};
use go_n3rdet::data::synth::one_scene;
use go_n3rdet::model::Detector;
use go_n3rdet::model::backbone::ResNet;
use go_n3rdet::model::neck3d::Neck3d;
use go_n3rdet::nn::{Ctx, ParamStore};
use go_n3rdet::{SeededRng, Tensor};

/// Large freed buffers are reused instead of being returned to the system (`kernels::alloc`).
#[global_allocator]
static GLOBAL: go_n3rdet::kernels::alloc::RecyclingAllocator =
    go_n3rdet::kernels::alloc::RecyclingAllocator;

fn batch_for(cfg: &Config, w: usize, h: usize, views: usize) -> (tempfile::TempDir, ViewBatch) {
    let dir = tempfile::tempdir().unwrap();
    let s = one_scene(dir.path(), views, w, h, 0).unwrap();
    let b = prepare(&s, &cfg.data, 0, true).unwrap();
    (dir, b)
}

/// Steps timed per op when `GO_N3RDET_OP_PROFILE` is set (after one warm-up step).
const PROFILED_STEPS: usize = 3;

fn bench_steps(c: &mut Criterion) {
    let mut g = group(c);
    // `small_no_oom`: the same step with OOM off, so OOM's share of a step is the difference
    for (name, w, h, views) in [
        ("tiny", 64, 48, 8),
        ("small", 160, 120, 30),
        ("small_no_oom", 160, 120, 30),
    ] {
        let (setup, profiled) = (OnceCell::new(), OnceCell::new());
        g.bench_function(format!("{name}_fwd_bwd"), |b| {
            let (_d, batch, det, store) = setup.get_or_init(|| {
                let mut cfg = Config::load(name.trim_end_matches("_no_oom")).unwrap();
                if name.ends_with("_no_oom") {
                    cfg.nerf.as_mut().unwrap().oom = false;
                }
                let (d, batch) = batch_for(&cfg, w, h, views);
                let (det, store) = Detector::new::<f32>(&cfg, 0);
                (d, batch, det, store)
            });
            let step = || {
                let ctx = Ctx::new(store, true);
                det.forward(&ctx, batch).total_loss().backward();
                store.zero_grad();
            };
            profiled.get_or_init(|| print_op_profile(name, step));
            b.iter(step)
        });
    }
    g.finish();
}

/// ResNet forward + backward on `imgs` with the presets' settings (stem and layer1 frozen, BN in eval mode), the
/// loss being the sum of the four stage outputs' means, as in `benches/pytorch_baseline.py`.
fn bench_resnet(c: &mut Criterion, name: &str, depth: usize, imgs: [usize; 4]) {
    let (setup, profiled) = (OnceCell::new(), OnceCell::new());
    group(c).bench_function(name, |b| {
        let (net, store, imgs) = setup.get_or_init(|| {
            let mut store = ParamStore::<f32>::new();
            let mut rng = SeededRng::new(0);
            let cfg = BackboneConfig {
                depth,
                width: 1.0,
                frozen_stages: 1,
                norm_eval: true,
                recompute: false,
            };
            let net = ResNet::new(&mut store, &mut rng, "backbone", &cfg);
            let imgs = Tensor::<f32>::rand_uniform(&imgs, -1.0, 1.0, &mut rng);
            (net, store, imgs)
        });
        let step = || {
            let ctx = Ctx::new(store, true);
            sum_of_means(&net.forward(&ctx, imgs)).backward();
            store.zero_grad();
        };
        profiled.get_or_init(|| print_op_profile(name, step));
        b.iter(step)
    });
}

/// IndoorImVoxelNeck forward + backward (train-mode BN) on a `cin` x 40x40x16 volume, loss as above.
fn bench_neck(c: &mut Criterion, name: &str, cin: usize, cout: usize) {
    let (setup, profiled) = (OnceCell::new(), OnceCell::new());
    group(c).bench_function(name, |b| {
        let (neck, store, vol) = setup.get_or_init(|| {
            let mut store = ParamStore::<f32>::new();
            let mut rng = SeededRng::new(0);
            let neck = Neck3d::new(&mut store, &mut rng, "neck_3d", cin, cout);
            let vol =
                Tensor::<f32>::rand_uniform(&[1, cin, 40, 40, 16], -1.0, 1.0, &mut rng).with_grad();
            (neck, store, vol)
        });
        let step = || {
            let ctx = Ctx::new(store, true);
            sum_of_means(&neck.forward(&ctx, vol)).backward();
            store.zero_grad();
            vol.zero_grad();
        };
        profiled.get_or_init(|| print_op_profile(name, step));
        b.iter(step)
    });
}

/// With `GO_N3RDET_OP_PROFILE` set: one warm-up step, then the wall time per op of [`PROFILED_STEPS`] steps.
fn print_op_profile(name: &str, step: impl Fn()) {
    if !go_n3rdet::kernels::tuning::op_profile_requested() {
        return;
    }
    step();
    profile::start();
    (0..PROFILED_STEPS).for_each(|_| step());
    let table = profile::table(&profile::stop(), PROFILED_STEPS);
    println!("\n{name}: wall time per op over {PROFILED_STEPS} steps\n\n{table}");
}

/// With `GO_N3RDET_OP_PROFILE` set: the seconds per step of forward, backward, clipping and AdamW, over
/// [`PROFILED_STEPS`] steps of `phases` (which returns the four for one step).
fn print_phases(name: &str, phases: impl Fn() -> [f64; 4]) {
    if !go_n3rdet::kernels::tuning::op_profile_requested() {
        return;
    }
    let mut sum = [0.0; 4];
    for _ in 0..PROFILED_STEPS {
        for (s, p) in sum.iter_mut().zip(phases()) {
            *s += p;
        }
    }
    let n = PROFILED_STEPS as f64;
    println!(
        "\n{name}: seconds per step: forward {:.3}, backward {:.3}, clip {:.3}, AdamW {:.3}\n",
        sum[0] / n,
        sum[1] / n,
        sum[2] / n,
        sum[3] / n
    );
}

fn sum_of_means(outs: &[Tensor<f32>]) -> Tensor<f32> {
    outs.iter()
        .fold(Tensor::zeros(&[]), |a: Tensor<f32>, t| a.add(&t.mean_all()))
}

/// The one criterion group of this bench, `detector`, with its sampling settings. The pieces that
/// `benches/pytorch_baseline.py` times in PyTorch are in it too, so that their names (and criterion's
/// `target/criterion/detector/<name>` folders, which the script reads) stay those of earlier notes.
fn group(c: &mut Criterion) -> criterion::BenchmarkGroup<'_, criterion::measurement::WallTime> {
    let mut g = c.benchmark_group("detector");
    g.sample_size(10)
        .warm_up_time(Duration::from_secs(2))
        .measurement_time(Duration::from_secs(10));
    g
}

fn bench_pieces(c: &mut Criterion) {
    bench_resnet(c, "resnet18_fwd_bwd_20x3x120x160", 18, [20, 3, 120, 160]);
    bench_neck(c, "neck3d_64ch_fwd_bwd_40x40x16", 64, 64);
    bench_resnet(c, "resnet50_fwd_bwd_8x3x360x480", 50, [8, 3, 360, 480]);
    bench_neck(c, "neck3d_256to128_fwd_bwd_40x40x16", 256, 128);
}

/// The configs of the whole-step comparison with the PyTorch port (`interop/pytorch/bench_step.py`): `small` and
/// the reduced `go-n3rdet-r50`.
const STEP_CONFIGS: [(&str, &str); 2] = [
    ("small", "small"),
    ("r50_reduced", "interop/pytorch/configs/r50-reduced.toml"),
];

/// One whole training step, forward + backward + gradient clipping + AdamW, on the pass that `go-n3rdet trace
/// --config C --seed 0` records (the same generated room, views and draws), so that the port times the same
/// work from that trace (`interop/pytorch/bench_step.py`).
fn bench_train_step(c: &mut Criterion) {
    use go_n3rdet::train::optim::{AdamW, AdamWConfig, clip_grad_norm};
    let mut g = group(c);
    for (name, path) in STEP_CONFIGS {
        let (setup, profiled) = (OnceCell::new(), OnceCell::new());
        g.bench_function(format!("train_step_{name}"), |b| {
            let (_d, batch, det, store, opt) = setup.get_or_init(|| {
                let root = concat!(env!("CARGO_MANIFEST_DIR"), "/");
                let cfg = Config::load(&if path.ends_with(".toml") {
                    format!("{root}{path}")
                } else {
                    path.to_string()
                })
                .unwrap();
                let d = tempfile::tempdir().unwrap();
                let scene = go_n3rdet::interchange::trace_scene(&cfg, 0, d.path()).unwrap();
                let batch = prepare(&scene, &cfg.data, 0, true).unwrap();
                let (det, store) = Detector::new::<f32>(&cfg, 0);
                let opt = AdamW::new(AdamWConfig::from_train(&cfg.train), &store);
                (
                    d,
                    batch,
                    det,
                    std::cell::RefCell::new(store),
                    std::cell::RefCell::new(opt),
                )
            });
            let step = || {
                let mut store = store.borrow_mut();
                {
                    let ctx = Ctx::new(&store, true).at_step(0);
                    det.forward(&ctx, batch).total_loss().backward();
                }
                clip_grad_norm(&store, det.cfg.train.grad_clip);
                opt.borrow_mut().step(&mut store, det.cfg.train.lr);
                store.zero_grad();
            };
            profiled.get_or_init(|| {
                print_op_profile(name, step);
                print_phases(name, || {
                    let mut store = store.borrow_mut();
                    let t0 = std::time::Instant::now();
                    let total = {
                        let ctx = Ctx::new(&store, true).at_step(0);
                        det.forward(&ctx, batch).total_loss()
                    };
                    let t1 = std::time::Instant::now();
                    total.backward();
                    drop(total);
                    let t2 = std::time::Instant::now();
                    clip_grad_norm(&store, det.cfg.train.grad_clip);
                    let t3 = std::time::Instant::now();
                    opt.borrow_mut().step(&mut store, det.cfg.train.lr);
                    store.zero_grad();
                    let t4 = std::time::Instant::now();
                    [t1 - t0, t2 - t1, t3 - t2, t4 - t3].map(|d| d.as_secs_f64())
                });
            });
            b.iter(step)
        });
    }
    g.finish();
}

criterion_group!(benches, bench_steps, bench_pieces, bench_train_step);
criterion_main!(benches);
