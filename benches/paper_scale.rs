//! Paper-scale time and peak resident memory, phase by phase. Not a criterion bench: one run takes minutes and
//! the figure that matters is the peak, so each case runs in its own child process.
//!
//! - `forward`: one eval-mode forward of `imvoxelnet-r50` (71 views at 480x360, 40x40x16 grid).
//! - `train`: one training step of `go-n3rdet-r101` (71 source + 30 target views at 480x360, 2048 rays,
//!   128 + 128 samples, OOM over 8 views): forward, backward, gradient clipping and AdamW, with the per-view
//!   backbone recomputation of docs/decisions.md, "Memory and time at paper scale" (`backbone.recompute = true`).
//!
//! Run: `cargo bench --bench paper_scale` (both cases), or pass a case and options after `--`:
//! `cargo bench --bench paper_scale -- train --views 20 --no-recompute` (fewer source views, and the graph keeping
//! every view's backbone activations, to measure what recomputation saves); `--config go-n3rdet-r50` times another
//! preset's step.

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use go_n3rdet::config::Config;
use go_n3rdet::data::pipeline::prepare;
use go_n3rdet::data::synth::one_scene;
use go_n3rdet::model::Detector;
use go_n3rdet::nn::Ctx;
use go_n3rdet::sysinfo::{peak_rss_bytes, reset_peak_rss, rss_bytes};
use go_n3rdet::train::optim::{AdamW, AdamWConfig, clip_grad_norm};

/// Large freed buffers are reused instead of being returned to the system (`kernels::alloc`).
#[global_allocator]
static GLOBAL: go_n3rdet::kernels::alloc::RecyclingAllocator =
    go_n3rdet::kernels::alloc::RecyclingAllocator;

fn gb(b: Option<u64>) -> f64 {
    b.unwrap_or(0) as f64 / 1e9
}

/// The highest phase peak so far (the kernel's mark is reset at each phase).
static PROCESS_PEAK: AtomicU64 = AtomicU64::new(0);

/// Times `f` and prints its seconds, the resident memory it started from and its peak.
fn phase<R>(name: &str, f: impl FnOnce() -> R) -> R {
    let start = gb(rss_bytes());
    reset_peak_rss();
    let t = Instant::now();
    let r = f();
    let peak = peak_rss_bytes();
    PROCESS_PEAK.fetch_max(peak.unwrap_or(0), Ordering::Relaxed);
    println!(
        "  {name:<22} {:>8.1} s   resident at start {start:>6.2} GB   peak {:>6.2} GB",
        t.elapsed().as_secs_f64(),
        gb(peak)
    );
    r
}

/// A synthetic ScanNet-layout scene with `views` views at 640x480 (resized to the preset's 480x360).
fn scene(views: usize) -> (tempfile::TempDir, go_n3rdet::data::scene::Scene) {
    let dir = tempfile::tempdir().unwrap();
    let s = one_scene(dir.path(), views, 640, 480, 0).unwrap();
    (dir, s)
}

fn forward() {
    let mut cfg = Config::load("imvoxelnet-r50").unwrap();
    cfg.data.nerf_target_views = 0;
    cfg.data.n_images = 71;
    let (_dir, s) = scene(71);
    let batch = prepare(&s, &cfg.data, 0, false).unwrap();
    let (det, store) = Detector::new::<f32>(&cfg, 0);
    println!("imvoxelnet-r50 eval forward, 71 views at 480x360:");
    let out = phase("forward", || det.forward(&Ctx::new(&store, false), &batch));
    println!("  {} boxes", out.detections.len());
}

fn train(preset: &str, views: usize, recompute: bool) {
    let mut cfg = Config::load(preset).unwrap();
    cfg.backbone.recompute = recompute;
    let targets = cfg.data.nerf_target_views;
    cfg.data.n_images = views + targets;
    let (_dir, s) = scene(views + targets);
    let batch = prepare(&s, &cfg.data, 0, true).unwrap();
    println!(
        "{preset} training step, {} source + {} target views at {}x{}, recompute = {recompute}:",
        batch.cameras.len(),
        batch.targets.len(),
        batch.image_hw.1,
        batch.image_hw.0
    );
    let (det, mut store) = Detector::new::<f32>(&cfg, 0);
    let ctx = Ctx::new(&store, true);
    let out = phase("forward", || det.forward(&ctx, &batch));
    let loss = out.total_loss();
    for (n, l) in &out.losses {
        print!("  {n} {:.4}", l.item());
    }
    println!();
    drop(out);
    phase("backward", || loss.backward());
    drop(loss);
    drop(ctx);
    let mut opt = AdamW::new(AdamWConfig::from_train(&cfg.train), &store);
    phase("clip + AdamW", || {
        let norm = clip_grad_norm(&store, cfg.train.grad_clip);
        opt.step(&mut store, cfg.train.lr);
        norm
    });
    println!(
        "  whole step peak {:.2} GB",
        gb(Some(PROCESS_PEAK.load(Ordering::Relaxed)))
    );
}

fn main() {
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| a != "--bench")
        .collect();
    let views = args
        .iter()
        .position(|a| a == "--views")
        .and_then(|i| args.get(i + 1))
        .map(|v| v.parse().expect("--views takes a number"))
        .unwrap_or(71);
    let recompute = !args.iter().any(|a| a == "--no-recompute");
    let preset = args
        .iter()
        .position(|a| a == "--config")
        .and_then(|i| args.get(i + 1))
        .map_or("go-n3rdet-r101", String::as_str);
    match args.first().map(String::as_str) {
        Some("forward") => forward(),
        Some("train") => train(preset, views, recompute),
        _ => {
            // each case in its own process, so that each peak is its own
            let exe = std::env::current_exe().unwrap();
            for case in ["forward", "train"] {
                let st = std::process::Command::new(&exe).arg(case).status().unwrap();
                assert!(st.success(), "case {case} failed");
            }
        }
    }
}
