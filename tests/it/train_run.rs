//! The training loop end to end on `tiny`: an interrupted and resumed run equals an uninterrupted one bit for
//! bit; a checkpoint write killed midway leaves the previous checkpoint loadable; training on one scene drives
//! its detection loss down and its mAP@0.25 up.

use std::path::Path;
use std::sync::Arc;

use go_n3rdet::config::Config;
use go_n3rdet::data::Layout;
use go_n3rdet::train::checkpoint;
use go_n3rdet::train::trainer::{Event, Length, TrainOptions, train};

fn make_data(dir: &Path, scenes: usize, views: usize) {
    crate::common::train_rooms(dir, scenes, views, 5);
}

fn options(data: &Path, out: &Path, cfg: Config, steps: u64) -> TrainOptions {
    TrainOptions::new(cfg, data, out, Length::Steps(steps), 11)
}

/// A freshly initialised `tiny` model (seed 1) and its AdamW, for checkpoint writes.
fn tiny_model_and_optimizer() -> (
    Config,
    go_n3rdet::nn::ParamStore<f32>,
    go_n3rdet::train::optim::AdamW<f32>,
) {
    let cfg = Config::load("tiny").unwrap();
    let (_, store) = go_n3rdet::model::detector::Detector::new::<f32>(&cfg, 1);
    let opt = go_n3rdet::train::optim::AdamW::new(
        go_n3rdet::train::optim::AdamWConfig::from_train(&cfg.train),
        &store,
    );
    (cfg, store, opt)
}

fn log_without_times(run: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run.join("log.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            v.as_object_mut().unwrap().remove("seconds");
            v
        })
        .collect()
}

#[test]
fn resumed_run_is_bit_identical_to_an_uninterrupted_one() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    make_data(&data, 2, 6);
    let mut cfg = Config::load("tiny").unwrap();
    cfg.train.repeat = 2; // 4 steps per epoch: the run crosses an epoch boundary and a milestone
    cfg.train.milestones = vec![1];
    let full = options(&data, &dir.path().join("full"), cfg.clone(), 7);
    let a = train::<f32>(&full, &mut |_| {}).unwrap();
    // interrupted after 3 steps (mid-epoch), then resumed in a new call
    let mut part = options(&data, &dir.path().join("part"), cfg, 7);
    part.stop_after = Some(3);
    let first = train::<f32>(&part, &mut |_| {}).unwrap();
    assert_eq!(first.steps, 3);
    // a fresh call without --resume refuses to overwrite the run
    let err = train::<f32>(&part, &mut |_| {}).unwrap_err();
    assert!(err.to_string().contains("--resume"), "{err}");
    // and --resume where there is nothing to continue is an error, not a silent fresh start
    let mut empty = options(
        &data,
        &dir.path().join("empty"),
        Config::load("tiny").unwrap(),
        7,
    );
    empty.resume = true;
    let err = train::<f32>(&empty, &mut |_| {}).unwrap_err().to_string();
    assert!(
        err.contains("no checkpoint") && err.contains("empty"),
        "{err}"
    );
    assert!(!dir.path().join("empty").join("log.jsonl").exists());
    part.stop_after = None;
    part.resume = true;
    let mut started_at = None;
    let b = train::<f32>(&part, &mut |e| {
        if let Event::Start(done, _) = e {
            started_at = Some(done)
        }
    })
    .unwrap();
    assert_eq!(started_at, Some(3));
    assert_eq!((a.steps, b.steps), (7, 7));
    let ca = checkpoint::load::<f32>(&a.checkpoint).unwrap();
    let cb = checkpoint::load::<f32>(&b.checkpoint).unwrap();
    assert_eq!(ca.state, cb.state);
    assert_eq!(ca.state.epoch, 1);
    let mut compared = 0;
    for (ea, eb) in ca.store.entries().iter().zip(cb.store.entries()) {
        assert_eq!(ea.name, eb.name);
        assert!(ea.value.bit_eq(&eb.value), "{} differs", ea.name);
        compared += 1;
    }
    assert!(compared > 50);
    assert_eq!(ca.moments.len(), cb.moments.len());
    for (n, (m, v)) in &ca.moments {
        let (m2, v2) = &cb.moments[n];
        let bits = |x: &[f32]| x.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(m), bits(m2), "exp_avg of {n}");
        assert_eq!(bits(v), bits(v2), "exp_avg_sq of {n}");
    }
    // training moved the parameters away from their initial values
    let (_, init) = go_n3rdet::model::detector::Detector::new::<f32>(&ca.config, 11);
    let moved = ca
        .store
        .entries()
        .iter()
        .filter(|e| e.trainable && !e.value.bit_eq(&init.get(&e.name)))
        .count();
    assert!(moved > 20, "only {moved} parameters changed");
    // the logs agree line for line (apart from timings), with the lr drop at the milestone
    let (la, lb) = (
        log_without_times(&dir.path().join("full")),
        log_without_times(&dir.path().join("part")),
    );
    assert_eq!(la, lb);
    assert_eq!(la.len(), 7);
    assert_eq!(la[3]["lr"].as_f64(), Some(2e-4));
    assert!((la[4]["lr"].as_f64().unwrap() - 2e-5).abs() < 1e-12);
    // the loss curve was drawn
    assert!(dir.path().join("part/loss.png").is_file());
}

/// Child half of the killed-write test: writes large checkpoints in a loop until killed.
#[test]
fn checkpoint_writer_child() {
    let Ok(dir) = std::env::var("GO_N3RDET_KILL_DIR") else {
        return; // only does something when spawned by the test below
    };
    let cfg = Config::load("small").unwrap();
    let (_, store) = go_n3rdet::model::detector::Detector::new::<f64>(&cfg, 3);
    let opt = go_n3rdet::train::optim::AdamW::new(
        go_n3rdet::train::optim::AdamWConfig::from_train(&cfg.train),
        &store,
    );
    for step in 2.. {
        let state = checkpoint::RunState {
            step,
            epoch: 0,
            seed: 3,
            data_rng: go_n3rdet::SeededRng::new(3).state(),
        };
        let p = Path::new(&dir).join(checkpoint::file_name(step));
        checkpoint::save(&p, &cfg, &store, &opt, &state).unwrap();
    }
}

#[test]
fn a_checkpoint_write_killed_midway_leaves_the_previous_one_loadable() {
    let dir = tempfile::tempdir().unwrap();
    let (cfg, store, opt) = tiny_model_and_optimizer();
    let state = checkpoint::RunState {
        step: 1,
        epoch: 0,
        seed: 1,
        data_rng: go_n3rdet::SeededRng::new(1).state(),
    };
    let first = dir.path().join(checkpoint::file_name(1));
    checkpoint::save(&first, &cfg, &store, &opt, &state).unwrap();
    let mut child = std::process::Command::new(std::env::current_exe().unwrap())
        .args([
            "--exact",
            "train_run::checkpoint_writer_child",
            "--nocapture",
        ])
        .env("GO_N3RDET_KILL_DIR", dir.path())
        .spawn()
        .unwrap();
    // wait until a write is under way, then kill the writer without warning
    let t = std::time::Instant::now();
    let tmp = loop {
        let found = std::fs::read_dir(dir.path())
            .unwrap()
            .filter_map(|e| e.ok().map(|e| e.path()))
            .find(|p| {
                p.to_string_lossy().ends_with(".tmp") && p.metadata().is_ok_and(|m| m.len() > 0)
            });
        if let Some(p) = found {
            break p;
        }
        assert!(
            t.elapsed().as_secs() < 120,
            "the child never started writing"
        );
        std::thread::sleep(std::time::Duration::from_millis(1));
    };
    child.kill().unwrap();
    child.wait().unwrap();
    // the half-written file is not a checkpoint; every listed checkpoint loads; the first is intact
    let listed = checkpoint::list(dir.path());
    assert!(
        listed
            .iter()
            .all(|(_, p)| !p.to_string_lossy().ends_with(".tmp"))
    );
    assert_eq!(listed[0].1, first);
    for (_, p) in &listed {
        if *p == first {
            let ck = checkpoint::load::<f32>(p).unwrap();
            assert_eq!(ck.state, state);
            for e in store.entries() {
                assert!(ck.store.get(&e.name).bit_eq(&e.value), "{}", e.name);
            }
        } else {
            checkpoint::load::<f64>(p).unwrap();
        }
    }
    if tmp.exists() {
        // what the killed write left behind is rejected with a message naming it
        let err = match checkpoint::load::<f64>(&tmp) {
            Err(e) => e.to_string(),
            Ok(_) => panic!("a killed write produced a complete file"),
        };
        assert!(err.contains(&tmp.display().to_string()), "{err}");
    }
}

#[test]
fn overfitting_one_scene_lowers_its_loss_and_raises_its_map() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    make_data(&data, 1, 10);
    let mut cfg = Config::load("tiny").unwrap();
    cfg.nerf = None; // the detection path: its loss and mAP are what this test watches
    cfg.data.n_images = 8; // of the scene's 10 views, in training and in evaluation
    cfg.test_n_images = 10;
    cfg.train.lr = 2e-3;
    cfg.backbone.frozen_stages = -1;
    cfg.backbone.norm_eval = false;
    cfg.train.backbone_lr_mult = 1.0;
    cfg.data.origin_shift_std = 0.0;
    cfg.train.repeat = 1;
    let scenes: Vec<Arc<go_n3rdet::data::Scene>> =
        go_n3rdet::train::trainer::load_split(&data, "train", Layout::Scannet).unwrap();
    let (det, init) = go_n3rdet::model::detector::Detector::new::<f32>(&cfg, 11);
    let before = go_n3rdet::train::trainer::validate(&det, &init, &scenes).unwrap();
    let opts = options(&data, &dir.path().join("run"), cfg, 100);
    let mut losses = Vec::new();
    let s = train::<f32>(&opts, &mut |e| {
        if let Event::Step(r) = e {
            losses.push(r.losses.iter().map(|l| l.1).sum::<f64>());
        }
    })
    .unwrap();
    let ck = checkpoint::load::<f32>(&s.checkpoint).unwrap();
    let after = go_n3rdet::train::trainer::validate(&det, &ck.store, &scenes).unwrap();
    let mean = |x: &[f64]| x.iter().sum::<f64>() / x.len() as f64;
    let (first, last) = (mean(&losses[..8]), mean(&losses[losses.len() - 8..]));
    eprintln!(
        "loss {first:.3} -> {last:.3}; mAP@0.25 {:.3} -> {:.3}",
        before.map[0], after.map[0]
    );
    assert!(last < 0.8 * first, "loss {first} -> {last}");
    assert!(
        // how far 100 steps fit one scene depends on the initialisation: 0.42 mAP@0.25 with the neck and head
        // weights drawn after PEOM's, 0.27 since PEOM draws from a stream of its own (the loss halves in both)
        after.map[0] > before.map[0] + 0.2 && after.map[0] > 0.25,
        "mAP@0.25 {} -> {}",
        before.map[0],
        after.map[0]
    );
}

#[test]
fn a_non_finite_loss_stops_the_run_and_names_the_last_good_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    make_data(&data, 1, 6);
    let mut cfg = Config::load("tiny").unwrap();
    cfg.train.lr = 1e30; // the first update sends every weight to ±1e30: the next forward overflows
    cfg.train.grad_clip = 0.0;
    let mut opts = options(&data, &dir.path().join("run"), cfg, 6);
    opts.checkpoint_every = 1;
    let err = train::<f32>(&opts, &mut |_| {}).unwrap_err().to_string();
    assert!(err.contains("training stopped"), "{err}");
    assert!(err.contains("step 2:") || err.contains("step 3:"), "{err}");
    let kept = checkpoint::list(&dir.path().join("run/checkpoints"));
    let (step, last) = kept.last().expect("the first step was checkpointed");
    assert!(err.contains(&last.display().to_string()), "{err}");
    // the last good checkpoint loads and holds finite values
    let ck = checkpoint::load::<f32>(last).unwrap();
    assert_eq!(ck.state.step, *step);
    assert!(
        ck.store
            .entries()
            .iter()
            .all(|e| e.value.data().iter().all(|v| v.is_finite()))
    );
}

#[test]
fn a_failed_checkpoint_write_removes_its_temporary_file_and_keeps_the_previous_one() {
    let dir = tempfile::tempdir().unwrap();
    let (cfg, store, opt) = tiny_model_and_optimizer();
    let state = |step| checkpoint::RunState {
        step,
        epoch: 0,
        seed: 1,
        data_rng: go_n3rdet::SeededRng::new(1).state(),
    };
    let first = dir.path().join(checkpoint::file_name(1));
    checkpoint::save(&first, &cfg, &store, &opt, &state(1)).unwrap();
    // inject a failure: the next checkpoint's name is taken by a non-empty directory, so the write succeeds
    // but the rename into place fails (as a full disk fails the write)
    let second = dir.path().join(checkpoint::file_name(2));
    std::fs::create_dir_all(second.join("blocker")).unwrap();
    let err = checkpoint::save(&second, &cfg, &store, &opt, &state(2))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("step-0000002.safetensors") && err.contains("cannot rename"),
        "{err}"
    );
    let left: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(left.iter().all(|n| !n.ends_with(".tmp")), "{left:?}");
    let listed = checkpoint::list(dir.path());
    assert_eq!(listed.last().unwrap().1, first);
    assert_eq!(checkpoint::load::<f32>(&first).unwrap().state, state(1));
}

/// Every `.png` (depth) of a generated data set: (path, bytes), to corrupt and restore.
fn depth_files(data: &Path) -> Vec<(std::path::PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    for scene in std::fs::read_dir(data.join("posed_images")).unwrap() {
        for f in std::fs::read_dir(scene.unwrap().path()).unwrap() {
            let p = f.unwrap().path();
            if p.extension().is_some_and(|e| e == "png") {
                let bytes = std::fs::read(&p).unwrap();
                out.push((p, bytes));
            }
        }
    }
    out.sort();
    out
}

#[test]
fn a_truncated_depth_png_stops_training_before_step_1_unless_frames_are_skipped() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    make_data(&data, 2, 6);
    let bad = data.join("posed_images/scene0001_00/00003.png");
    let bytes = std::fs::read(&bad).unwrap();
    std::fs::write(&bad, &bytes[..bytes.len() / 2]).unwrap();
    let cfg = Config::load("tiny").unwrap();
    let opts = options(&data, &dir.path().join("run"), cfg.clone(), 2);
    let mut steps = 0;
    let err = train::<f32>(&opts, &mut |e| {
        if let Event::Step(_) = e {
            steps += 1
        }
    })
    .unwrap_err()
    .to_string();
    assert_eq!(steps, 0);
    assert!(
        err.contains(&bad.display().to_string())
            && err.contains("truncated")
            && err.contains("--skip-bad-frames"),
        "{err}"
    );
    assert!(checkpoint::list(&dir.path().join("run/checkpoints")).is_empty());
    // with --skip-bad-frames the same run trains, and says which frame it left out
    let mut skip = options(&data, &dir.path().join("skip"), cfg, 2);
    skip.skip_bad_frames = true;
    let mut warnings = Vec::new();
    let done = train::<f32>(&skip, &mut |e| {
        if let Event::Warning(w) = e {
            warnings.push(w.to_string())
        }
    })
    .unwrap();
    assert_eq!(done.steps, 2);
    assert_eq!(warnings.len(), 1, "{warnings:?}");
    assert!(
        warnings[0].contains("skipped frame 00003 of scene0001_00")
            && warnings[0].contains("00003.png"),
        "{warnings:?}"
    );
}

#[test]
fn a_file_broken_mid_run_stops_with_a_checkpoint_and_resumes_bit_identically() {
    let dir = tempfile::tempdir().unwrap();
    let (clean, flaky) = (dir.path().join("clean"), dir.path().join("flaky"));
    make_data(&clean, 2, 6);
    make_data(&flaky, 2, 6);
    let mut cfg = Config::load("tiny").unwrap();
    cfg.train.repeat = 2;
    let a = train::<f32>(
        &options(&clean, &dir.path().join("a"), cfg.clone(), 8),
        &mut |_| {},
    )
    .unwrap();
    // after step 2, every depth image of the flaky copy is truncated on disk
    let originals = depth_files(&flaky);
    let mut opts = options(&flaky, &dir.path().join("b"), cfg, 8);
    let err = train::<f32>(&opts, &mut |e| {
        if let Event::Step(r) = e
            && r.step == 2
        {
            for (p, b) in &originals {
                std::fs::write(p, &b[..b.len() / 2]).unwrap();
            }
        }
    })
    .unwrap_err()
    .to_string();
    let ckpts = checkpoint::list(&dir.path().join("b/checkpoints"));
    let (stopped, ck) = ckpts
        .last()
        .cloned()
        .expect("a checkpoint of the last completed step");
    assert!((2..8).contains(&stopped), "stopped at {stopped}");
    assert!(
        err.contains("training stopped")
            && err.contains(&ck.display().to_string())
            && err.contains(".png")
            && err.contains(&format!("the {stopped} completed step(s)")),
        "{err}"
    );
    // the files are restored; --resume continues from the checkpoint and ends where the clean run ended
    for (p, b) in &originals {
        std::fs::write(p, b).unwrap();
    }
    opts.resume = true;
    let b = train::<f32>(&opts, &mut |_| {}).unwrap();
    let (ca, cb) = (
        checkpoint::load::<f32>(&a.checkpoint).unwrap(),
        checkpoint::load::<f32>(&b.checkpoint).unwrap(),
    );
    assert_eq!((ca.state.step, cb.state.step), (8, 8));
    for (ea, eb) in ca.store.entries().iter().zip(cb.store.entries()) {
        assert!(ea.value.bit_eq(&eb.value), "{} differs", ea.name);
    }
    assert_eq!(
        log_without_times(&dir.path().join("a")),
        log_without_times(&dir.path().join("b"))
    );
}

#[test]
fn without_depth_maps_the_nerf_rays_train_the_photometric_loss_alone_with_a_warning() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    make_data(&data, 2, 6);
    for (p, _) in depth_files(&data) {
        std::fs::remove_file(p).unwrap();
    }
    let cfg = Config::load("tiny").unwrap();
    assert!(cfg.nerf.as_ref().is_some_and(|n| n.depth_loss));
    let opts = options(&data, &dir.path().join("run"), cfg, 3);
    let mut warnings = Vec::new();
    train::<f32>(&opts, &mut |e| {
        if let Event::Warning(w) = e {
            warnings.push(w.to_string())
        }
    })
    .unwrap();
    assert_eq!(warnings.len(), 1, "{warnings:?}");
    assert!(
        warnings[0].contains("2 of 2 training scenes")
            && warnings[0].contains("photometric loss L_c only"),
        "{warnings:?}"
    );
    let log = std::fs::read_to_string(dir.path().join("run/log.jsonl")).unwrap();
    let lines: Vec<serde_json::Value> = log
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 3);
    for l in &lines {
        let nvs = l["losses"]["nvs_loss"].as_f64().unwrap();
        let depth = l["losses"]["depth_loss"].as_f64().unwrap();
        assert!(nvs > 1e-4 && nvs.is_finite(), "{l}");
        assert_eq!(depth, 0.0, "{l}");
    }
}
