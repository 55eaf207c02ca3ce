//! One forward pass of `imvoxelnet-r50` at paper scale (71 source views at 480x360, 40x40x16 grid) in eval mode,
//! with its time and peak resident memory. Not a criterion bench: one run takes seconds and the figure that
//! matters is the peak.
//!
//! Run: `cargo bench --bench paper_scale`

use go_n3rdet::config::Config;
use go_n3rdet::data::pipeline::prepare;
use go_n3rdet::data::synth::{SynthOptions, generate};
use go_n3rdet::data::{Layout, scannet};
use go_n3rdet::model::Detector;
use go_n3rdet::nn::Ctx;
use go_n3rdet::sysinfo::peak_rss_bytes;

fn main() {
    let mut cfg = Config::load("imvoxelnet-r50").unwrap();
    cfg.data.nerf_target_views = 0;
    cfg.data.n_images = 71;
    let dir = tempfile::tempdir().unwrap();
    let o = SynthOptions {
        scenes: 1,
        views: 71,
        seed: 0,
        width: 640,
        height: 480,
        layout: Layout::Scannet,
        splits: vec!["train".into()],
    };
    generate(dir.path(), &o, &|_, _| {}).unwrap();
    let s = scannet::read_scene(dir.path(), "scene0000_00").unwrap();
    let batch = prepare(&s, &cfg.data, 0, false).unwrap();
    let before = peak_rss_bytes().unwrap_or(0) as f64 / 1e9;
    let (det, store) = Detector::new::<f32>(&cfg, 0);
    let t = std::time::Instant::now();
    let out = det.forward(&Ctx::new(&store, false), &batch);
    let secs = t.elapsed().as_secs_f64();
    let peak = peak_rss_bytes().unwrap_or(0) as f64 / 1e9;
    println!(
        "imvoxelnet-r50 forward, {} views at {}x{}: {secs:.2} s, peak RSS {peak:.2} GB (data + setup {before:.2} GB), {} boxes",
        batch.cameras.len(),
        batch.image_hw.1,
        batch.image_hw.0,
        out.detections.len()
    );
}
