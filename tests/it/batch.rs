//! Batches of scenes and their sharing by several processes (docs/decisions.md, "Batches"; docs/distributed.md),
//! without MPI: the ranks are threads of this test, exchanging through [`ThreadRanks`]. The ordered mean is the
//! left fold in scene order at every rank count; two ranks train `tiny` at B = 2 bit for bit as one process, and
//! a run stopped by two ranks resumes in one process bit for bit; BN statistics are applied scene after scene;
//! the logged losses are the scenes' means.

use std::path::Path;
use std::sync::{Arc, Barrier, Mutex};

use go_n3rdet::config::Config;
use go_n3rdet::model::detector::Detector;
use go_n3rdet::nn::{Ctx, layers::apply_running_stats};
use go_n3rdet::train::batch::{ordered_mean, segment};
use go_n3rdet::train::checkpoint;
use go_n3rdet::train::collective::{Collective, Single};
use go_n3rdet::train::optim::{AdamW, AdamWConfig};
use go_n3rdet::train::trainer::{Length, TrainOptions, train, train_on};

use crate::common::{in_pool, tiny_scene_batch};

/// The ranks of a run as threads of one process: every exchange posts into a shared table and waits for the
/// others twice (once before reading, once before the table may be written again).
struct ThreadRanks {
    rank: usize,
    size: usize,
    table: Arc<Mutex<Vec<Vec<Vec<u8>>>>>,
    barrier: Arc<Barrier>,
}

impl ThreadRanks {
    fn group(size: usize) -> Vec<ThreadRanks> {
        let table = Arc::new(Mutex::new(vec![Vec::new(); size]));
        let barrier = Arc::new(Barrier::new(size));
        (0..size)
            .map(|rank| ThreadRanks {
                rank,
                size,
                table: table.clone(),
                barrier: barrier.clone(),
            })
            .collect()
    }
    fn exchange(&self, mine: Vec<Vec<u8>>, pick: impl Fn(&[Vec<u8>]) -> Vec<u8>) -> Vec<Vec<u8>> {
        self.table.lock().unwrap()[self.rank] = mine;
        self.barrier.wait();
        let out = self.table.lock().unwrap().iter().map(|m| pick(m)).collect();
        self.barrier.wait();
        out
    }
}

impl Collective for ThreadRanks {
    fn rank(&self) -> usize {
        self.rank
    }
    fn size(&self) -> usize {
        self.size
    }
    fn all_gather(&self, mine: &[u8]) -> Vec<Vec<u8>> {
        self.exchange(vec![mine.to_vec()], |m| m[0].clone())
    }
    fn all_to_all(&self, to: Vec<Vec<u8>>) -> Vec<Vec<u8>> {
        let r = self.rank;
        self.exchange(to, move |m| m[r].clone())
    }
    fn abort(&self, code: i32) -> ! {
        panic!("rank {} aborted with {code}", self.rank)
    }
    fn describe(&self) -> String {
        format!("thread rank {} of {}", self.rank, self.size)
    }
}

/// Runs `f(rank)` on every rank of a group of `size` threads; the results in rank order.
fn on_ranks<R: Send>(size: usize, f: impl Fn(&ThreadRanks) -> R + Sync) -> Vec<R> {
    let ranks = ThreadRanks::group(size);
    std::thread::scope(|s| {
        let handles: Vec<_> = ranks.iter().map(|r| s.spawn(|| f(r))).collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    })
}

fn bits(xs: &[f32]) -> Vec<u32> {
    xs.iter().map(|x| x.to_bits()).collect()
}

#[test]
fn segments_cover_the_vector_once_in_order() {
    for (len, n) in [(10, 3), (2, 4), (1001, 6), (0, 2)] {
        let parts: Vec<_> = (0..n).map(|j| segment(len, n, j)).collect();
        assert_eq!(parts[0].start, 0);
        assert_eq!(parts[n - 1].end, len);
        assert!(parts.windows(2).all(|w| w[0].end == w[1].start));
        let sizes: Vec<usize> = parts.iter().map(|p| p.len()).collect();
        assert!(
            sizes.iter().max().unwrap() - sizes.iter().min().unwrap() <= 1,
            "{sizes:?}"
        );
    }
}

#[test]
fn the_ordered_mean_is_the_left_fold_in_scene_order_at_every_rank_count() {
    // 12 scenes of 1001 values over twelve orders of magnitude, so that the order of the additions shows
    let (scenes, len) = (12usize, 1001usize);
    let g: Vec<Vec<f32>> = (0..scenes)
        .map(|s| {
            (0..len)
                .map(|i| {
                    let x = ((s * 7919 + i * 104_729) % 1000) as f32 / 1000.0 - 0.5;
                    x * 10f32.powi(((s * 5 + i) % 13) as i32 - 6)
                })
                .collect()
        })
        .collect();
    let mut fold = g[0].clone();
    for gs in &g[1..] {
        fold.iter_mut().zip(gs).for_each(|(a, &x)| *a += x);
    }
    fold.iter_mut().for_each(|x| *x /= scenes as f32);
    // the same sum pairwise differs somewhere: the test can tell orders apart
    let pairwise: Vec<f32> = (0..len)
        .map(|i| {
            let mut v: Vec<f32> = g.iter().map(|gs| gs[i]).collect();
            while v.len() > 1 {
                v = v.chunks(2).map(|c| c.iter().sum()).collect();
            }
            v[0] / scenes as f32
        })
        .collect();
    assert_ne!(bits(&pairwise), bits(&fold));
    for n in [1, 2, 3, 4, 6, 12] {
        let b = scenes / n;
        let results = on_ranks(n, |r| {
            ordered_mean::<f32>(r, &g[r.rank * b..(r.rank + 1) * b], len)
        });
        for (rank, m) in results.iter().enumerate() {
            assert_eq!(bits(m), bits(&fold), "{n} ranks, rank {rank}");
        }
    }
    // one scene: the gradient itself, undivided
    assert_eq!(
        bits(&ordered_mean::<f32>(&Single, &g[..1], len)),
        bits(&g[0])
    );
}

fn make_data(dir: &Path) {
    crate::common::train_rooms(dir, 3, 6, 9);
}

fn assert_same_run(a: &Path, b: &Path) {
    let (ca, cb) = (
        checkpoint::load::<f32>(a).unwrap(),
        checkpoint::load::<f32>(b).unwrap(),
    );
    assert_eq!(ca.state, cb.state);
    for (ea, eb) in ca.store.entries().iter().zip(cb.store.entries()) {
        assert!(ea.value.bit_eq(&eb.value), "{} differs", ea.name);
    }
    for (n, (m, v)) in &ca.moments {
        let (m2, v2) = &cb.moments[n];
        assert_eq!((bits(m), bits(v)), (bits(m2), bits(v2)), "moments of {n}");
    }
}

fn log_lines(run: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run.join("log.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            // timings, and what ranks exchanged (threads here: nothing counted)
            for k in ["seconds", "exchange_bytes", "exchange_seconds"] {
                v.as_object_mut().unwrap().remove(k);
            }
            v
        })
        .collect()
}

#[test]
fn two_ranks_train_like_one_process_and_a_stopped_run_resumes_in_one() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    make_data(&data);
    let mut cfg = Config::load("tiny").unwrap();
    cfg.train.batch_size = 2;
    cfg.train.repeat = 2; // 3 steps per epoch of 2 scenes: the 4-step run crosses an epoch end
    cfg.train.milestones = vec![1];
    let opts = |out: &str| {
        TrainOptions::new(
            cfg.clone(),
            &data,
            &dir.path().join(out),
            Length::Steps(4),
            3,
        )
    };
    // one process, at 1 and at 2 threads
    let one = in_pool(1, || train::<f32>(&opts("one"), &mut |_| {}).unwrap());
    let two_threads = in_pool(2, || {
        train::<f32>(&opts("two-threads"), &mut |_| {}).unwrap()
    });
    assert_eq!(one.steps, 4);
    assert_same_run(&one.checkpoint, &two_threads.checkpoint);
    // two ranks of one scene each, stopped after 2 steps, then resumed by one process
    let mut shared = opts("shared");
    shared.stop_after = Some(2);
    let ranks = on_ranks(2, |r| {
        train_on::<f32>(&shared, r, &mut |_| {}).unwrap().steps
    });
    assert_eq!(ranks, vec![2, 2]);
    shared.stop_after = None;
    shared.resume = true;
    // resuming at another batch size is refused, naming the run's
    let mut other = shared.clone();
    other.config.train.batch_size = 1;
    let e = train::<f32>(&other, &mut |_| {}).unwrap_err().to_string();
    assert!(e.contains("--batch-size 2"), "{e}");
    let resumed = train::<f32>(&shared, &mut |_| {}).unwrap();
    assert_same_run(&one.checkpoint, &resumed.checkpoint);
    assert_eq!(
        log_lines(&dir.path().join("one")),
        log_lines(&dir.path().join("shared"))
    );
    // and two ranks all the way
    let full = opts("shared-full");
    on_ranks(2, |r| train_on::<f32>(&full, r, &mut |_| {}).unwrap());
    let last = checkpoint::list(&dir.path().join("shared-full/checkpoints"));
    assert_same_run(&one.checkpoint, &last.last().unwrap().1);
    // at B = 1 the same data and seed train another model
    let mut single = opts("b1");
    single.config.train.batch_size = 1;
    let b1 = train::<f32>(&single, &mut |_| {}).unwrap();
    let (c1, c2) = (
        checkpoint::load::<f32>(&b1.checkpoint).unwrap(),
        checkpoint::load::<f32>(&one.checkpoint).unwrap(),
    );
    assert!(
        c1.store
            .entries()
            .iter()
            .zip(c2.store.entries())
            .any(|(a, b)| !a.value.bit_eq(&b.value))
    );
}

#[test]
fn a_batch_the_ranks_cannot_share_or_larger_than_an_epoch_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    make_data(&data);
    let mut cfg = Config::load("tiny").unwrap();
    cfg.train.batch_size = 3;
    let o = TrainOptions::new(
        cfg.clone(),
        &data,
        &dir.path().join("odd"),
        Length::Steps(2),
        0,
    );
    let errs = on_ranks(2, |r| {
        train_on::<f32>(&o, r, &mut |_| {}).unwrap_err().to_string()
    });
    assert!(
        errs[0].contains("batch_size = 3") && errs[0].contains("2 processes"),
        "{}",
        errs[0]
    );
    assert!(errs[0].contains("--batch-size 4"), "{}", errs[0]);
    cfg.train.batch_size = 7; // 3 scenes x repeat 2 = 6 per epoch
    cfg.train.repeat = 2;
    let o = TrainOptions::new(cfg, &data, &dir.path().join("big"), Length::Steps(2), 0);
    let e = train::<f32>(&o, &mut |_| {}).unwrap_err().to_string();
    assert!(e.contains("larger than an epoch"), "{e}");
}

#[test]
fn a_batch_updates_bn_scene_after_scene_and_logs_the_mean_losses() {
    let cfg = Config::load("tiny").unwrap();
    let (_da, a) = tiny_scene_batch(&cfg, 1);
    let (_db, b) = tiny_scene_batch(&cfg, 2);
    let (det, store0) = Detector::new::<f32>(&cfg, 4);
    // each scene alone: its losses and BN statistics
    let alone = |batch| {
        let ctx = Ctx::new(&store0, true).at_step(0);
        let out = det.forward(&ctx, batch);
        let losses: Vec<(String, f64)> = out
            .losses
            .iter()
            .map(|(n, l)| (n.clone(), l.item() as f64))
            .collect();
        drop(out);
        (losses, ctx.bn_stats.into_inner())
    };
    let ((la, sa), (lb, sb)) = (alone(&a), alone(&b));
    let mut store = store0.clone();
    let mut opt = AdamW::new(AdamWConfig::from_train(&cfg.train), &store);
    let (losses, _) = go_n3rdet::train::batch::step(
        &det,
        &mut store,
        &mut opt,
        &Single,
        &[a, b],
        (0, 1e-4),
        35.0,
    )
    .unwrap();
    for ((n, v), ((na, va), (nb, vb))) in losses.iter().zip(la.iter().zip(&lb)) {
        assert!(n == na && n == nb);
        assert_eq!(*v, (va + vb) / 2.0, "{n}");
    }
    // running mean of the first BN: m1 = 0.9·m0 + 0.1·μa, then m2 = 0.9·m1 + 0.1·μb (PyTorch's momentum 0.1)
    let (name, st_a) = &sa[0];
    let st_b = &sb.iter().find(|(n, _)| n == name).unwrap().1;
    let m0 = store0.get(&format!("{name}.running_mean")).to_f64_vec();
    let m2 = store.get(&format!("{name}.running_mean")).to_f64_vec();
    for c in 0..m0.len() {
        let m1 = ((1.0 - 0.1) * m0[c] + 0.1 * st_a.mean[c]) as f32 as f64;
        let want = ((1.0 - 0.1) * m1 + 0.1 * st_b.mean[c]) as f32;
        assert_eq!(m2[c] as f32, want, "{name} channel {c}");
    }
    assert_eq!(
        store.get(&format!("{name}.num_batches_tracked")).item(),
        2.0
    );
    // the same rule as applying the two scenes' statistics one after the other
    let mut seq = store0.clone();
    apply_running_stats(&mut seq, &sa).unwrap();
    apply_running_stats(&mut seq, &sb).unwrap();
    for e in seq.entries().iter().filter(|e| e.name.contains("running_")) {
        assert!(e.value.bit_eq(&store.get(&e.name)), "{}", e.name);
    }
}

#[test]
fn an_ablation_shared_by_two_ranks_gives_the_table_of_one_process() {
    let dir = tempfile::tempdir().unwrap();
    let opts = |out: &str| go_n3rdet::ablate::AblateOptions {
        out: dir.path().join(out),
        rows: vec!["naive".into()],
        seeds: 2,
        steps: 4,
        scenes: 4,
        views: 6,
        base: "tiny".into(),
        data_seed: 1,
        pretrain_steps: 0,
    };
    let one = go_n3rdet::ablate::run(&opts("one"), &mut |_| {}).unwrap();
    let shared = opts("shared");
    // rank 1 trains seed 1 while rank 0 trains seed 0
    let seen = on_ranks(2, |r| {
        let mut runs = Vec::new();
        go_n3rdet::ablate::run_shared(&shared, r, &mut |e| {
            if let go_n3rdet::ablate::AblateEvent::Run { seed, .. } = e {
                runs.push(seed)
            }
        })
        .unwrap();
        runs
    });
    assert_eq!(seen, vec![vec![0], vec![1]]);
    let table = |out: &str| -> serde_json::Value {
        let text = std::fs::read_to_string(dir.path().join(out).join("table.json")).unwrap();
        serde_json::from_str(&text).unwrap()
    };
    let (a, b) = (table("one"), table("shared"));
    for (ra, rb) in a["runs"]
        .as_array()
        .unwrap()
        .iter()
        .zip(b["runs"].as_array().unwrap())
    {
        assert_eq!(ra["map"], rb["map"]);
        assert_eq!(ra["seed"], rb["seed"]);
    }
    assert_eq!(a["runs"].as_array().unwrap().len(), 2);
    let rows = b["rows"].as_array().unwrap();
    assert_eq!(
        rows[0]["seeds_map25"],
        serde_json::json!(one[0].seeds_map25)
    );
    assert_eq!(rows[0]["map25"], serde_json::json!(one[0].map25));
}
