//! Helpers shared by the integration tests.
#![allow(dead_code)]

use go_n3rdet::autograd::gradcheck::{GradcheckOpts, gradcheck};
use go_n3rdet::{SeededRng, Tensor};

/// A seeded f64 tensor uniform in [lo, hi).
pub fn rt(shape: &[usize], lo: f64, hi: f64, seed: u64) -> Tensor<f64> {
    Tensor::rand_uniform(shape, lo, hi, &mut SeededRng::new(seed))
}

/// Values in ±[0.1, 2): away from the kinks of relu, abs, clamp and friends.
pub fn away_from_zero(shape: &[usize], seed: u64) -> Tensor<f64> {
    let mut r = SeededRng::new(seed);
    let v: Vec<f64> = (0..shape.iter().product::<usize>())
        .map(|_| {
            let m = r.uniform_range(0.1, 2.0);
            if r.uniform() < 0.5 { -m } else { m }
        })
        .collect();
    Tensor::from_vec(v, shape)
}

/// Asserts that the analytic gradient of `f` matches central differences.
pub fn check(f: impl Fn(&[Tensor<f64>]) -> Tensor<f64>, inputs: Vec<Tensor<f64>>) {
    check_with(f, inputs, GradcheckOpts::default());
}

/// [`check`] with explicit tolerances.
pub fn check_with(
    f: impl Fn(&[Tensor<f64>]) -> Tensor<f64>,
    inputs: Vec<Tensor<f64>>,
    opts: GradcheckOpts,
) {
    if let Err(e) = gradcheck(f, &inputs, opts) {
        panic!("gradient mismatch: {e}");
    }
}

/// Runs `f` on a fresh rayon pool with `n` threads.
pub fn in_pool<R: Send>(n: usize, f: impl FnOnce() -> R + Send) -> R {
    rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .build()
        .unwrap()
        .install(f)
}

/// A one-scene synthetic data set (6 views of 64x48) and the training batch `cfg` makes of it with `seed`.
pub fn tiny_scene_batch(
    cfg: &go_n3rdet::config::Config,
    seed: u64,
) -> (tempfile::TempDir, go_n3rdet::data::pipeline::ViewBatch) {
    let dir = tempfile::tempdir().unwrap();
    let s = go_n3rdet::data::synth::one_scene(dir.path(), 6, 64, 48, 2).unwrap();
    let b = go_n3rdet::data::pipeline::prepare(&s, &cfg.data, seed, true).unwrap();
    (dir, b)
}

/// The closed-form fill shared with the PyTorch fixture scripts (`fixtures/torch_golden/make_fixtures.py`):
/// v_i = offset + scale · sin(0.7 i + 0.001 key(name)), key a polynomial hash of the name.
pub fn formula(name: &str, n: usize, scale: f64, offset: f64) -> Vec<f64> {
    let key = name
        .chars()
        .fold(0u64, |k, c| (k * 31 + c as u64) % 1_000_003);
    (0..n)
        .map(|i| offset + scale * (0.7 * i as f64 + 0.001 * key as f64).sin())
        .collect()
}

/// An input tensor filled by [`formula`] with scale 1 (the scripts' `inp`).
pub fn input<T: go_n3rdet::Float>(name: &str, shape: &[usize]) -> Tensor<T> {
    Tensor::from_f64s(&formula(name, shape.iter().product(), 1.0, 0.0), shape)
}

/// `scenes` generated rooms of `views` views at 64x48 with `seed`, all in the train split of `dir` (ScanNet
/// layout): the data of the training tests.
pub fn train_rooms(dir: &std::path::Path, scenes: usize, views: usize, seed: u64) {
    let o = go_n3rdet::data::synth::SynthOptions {
        scenes,
        views,
        seed,
        width: 64,
        height: 48,
        layout: go_n3rdet::data::Layout::Scannet,
        splits: vec!["train".into()],
    };
    go_n3rdet::data::synth::generate(dir, &o, &|_, _| {}).unwrap();
}
