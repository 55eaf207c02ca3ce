//! A trace carries every random draw of its pass (docs/trace-format.md): replaying the recorded draws on a batch
//! whose own seed would draw others reproduces the traced losses and gradients bit for bit, while drawing live
//! from that seed does not; the trace names them `input.nerf.*` with the shapes the format gives.

use go_n3rdet::config::{Config, Sampler};
use go_n3rdet::model::detector::Detector;
use go_n3rdet::nn::{Ctx, Draw};

use crate::common::tiny_scene_batch;

/// What a pass gives: its losses and gradients as bits, and its draws.
type Pass = (Vec<(String, u64)>, Vec<Vec<u64>>, Vec<Draw>);

/// One training pass of `tiny` over `batch`, recording its draws or replaying `replay`.
fn pass(
    cfg: &Config,
    batch: &go_n3rdet::data::pipeline::ViewBatch,
    replay: Option<Vec<Draw>>,
) -> Pass {
    let (det, store) = Detector::new::<f64>(cfg, 3);
    let ctx = Ctx::new(&store, true).at_step(0);
    let ctx = match replay {
        Some(d) => ctx.replaying_draws(d),
        None => ctx.recording_draws(),
    };
    let out = det.forward(&ctx, batch);
    let losses = out
        .losses
        .iter()
        .map(|(n, l)| (n.clone(), l.item().to_bits()))
        .collect();
    out.total_loss().backward();
    drop(out);
    let grads = store
        .entries()
        .iter()
        .filter_map(|e| e.value.grad())
        .map(|g| g.data().iter().map(|x| x.to_bits()).collect())
        .collect();
    let draws = ctx.draws.unwrap().values.into_inner();
    (losses, grads, draws)
}

#[test]
fn replayed_draws_reproduce_the_pass_that_recorded_them() {
    for sampler in [Sampler::Dis, Sampler::Uniform] {
        let mut cfg = Config::load("tiny").unwrap();
        cfg.nerf.as_mut().unwrap().sampler = sampler;
        let (_dir, batch) = tiny_scene_batch(&cfg, 4);
        let (losses, grads, draws) = pass(&cfg, &batch, None);
        let names: Vec<&str> = draws.iter().map(|d| d.0.as_str()).collect();
        let mut want = vec![
            "nerf.ray_origin",
            "nerf.ray_dir",
            "nerf.ray_rgb",
            "nerf.ray_depth",
            "nerf.uniform_depths",
        ];
        if sampler == Sampler::Dis {
            want.push("nerf.dis_u");
        }
        assert_eq!(names, want);
        let nerf = cfg.nerf.as_ref().unwrap();
        let rays = draws[0].1[0];
        assert!(rays > 0 && rays <= nerf.n_rays);
        assert_eq!(draws[4].1, vec![rays, nerf.n_uniform]);
        for d in &draws {
            assert_eq!(d.1.iter().product::<usize>(), d.2.len(), "{}", d.0);
        }
        // the same scene drawn from another seed: other rays, other losses
        let mut other = batch.clone();
        other.seed ^= 0x55;
        let (live, _, live_draws) = pass(&cfg, &other, None);
        assert_ne!(live_draws[1].2, draws[1].2); // other ray directions
        assert_ne!(live, losses);
        // the recorded draws replayed on it: the recording pass, bit for bit
        let (replayed, replayed_grads, _) = pass(&cfg, &other, Some(draws));
        assert_eq!(replayed, losses);
        assert_eq!(replayed_grads, grads);
    }
}

#[test]
fn a_trace_names_its_draws_as_inputs_and_its_sample_depths() {
    let cfg = Config::load("tiny").unwrap();
    let (_dir, batch) = tiny_scene_batch(&cfg, 2);
    let arrays = go_n3rdet::interchange::trace_tensors::<f32>(&cfg, 0, &batch).unwrap();
    let get = |n: &str| {
        arrays
            .iter()
            .find(|a| a.name == n)
            .unwrap_or_else(|| panic!("{n}"))
    };
    let rays = get("input.nerf.ray_origin").shape[0];
    assert_eq!(get("input.nerf.ray_dir").shape, vec![rays, 3]);
    assert_eq!(get("input.nerf.ray_depth").shape, vec![rays]);
    let nerf = cfg.nerf.as_ref().unwrap();
    let z = get("act.nerf.sample_depths");
    assert_eq!(z.shape, vec![rays, nerf.n_uniform + nerf.n_importance]);
    // the union of the recorded uniform depths and DIS's, sorted per ray
    let zu = &get("input.nerf.uniform_depths").data;
    for r in 0..rays {
        let row = &z.data[r * z.shape[1]..(r + 1) * z.shape[1]];
        assert!(row.windows(2).all(|w| w[0] <= w[1]), "ray {r} unsorted");
        for &u in &zu[r * nerf.n_uniform..(r + 1) * nerf.n_uniform] {
            assert!(
                row.iter().any(|&x| (x - u).abs() <= 1e-6 * u.abs()),
                "ray {r}: {u} missing"
            );
        }
    }
    // inputs come before parameters
    let first_param = arrays
        .iter()
        .position(|a| a.name.starts_with("param."))
        .unwrap();
    let last_input = arrays
        .iter()
        .rposition(|a| a.name.starts_with("input."))
        .unwrap();
    assert!(last_input < first_param);
}
