//! `go-n3rdet demo`: the whole tool on built-in defaults. Synthetic train and val rooms are generated, the
//! `small` preset is trained from scratch for as many steps as fit the time budget (measured on this machine
//! first, then fixed, so the run itself is deterministic and can be repeated with `train --steps N`), the model
//! is evaluated on the held-out rooms, and a report with the metrics table, the loss curve and detection
//! pictures is written.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use crate::config::Config;
use crate::data::Layout;
use crate::data::synth::{SynthOptions, generate};
use crate::error::{Error, Result};
use crate::eval::detect::{format_table, predict_scenes, score, to_json};
use crate::model::detector::Detector;
use crate::nn::Ctx;
use crate::train::trainer::{Event, Length, TrainOptions, load_split, train};

/// Demo settings.
#[derive(Clone, Debug)]
pub struct DemoOptions {
    /// Output folder.
    pub out: PathBuf,
    /// Total time budget in minutes (generation, training, evaluation, pictures).
    pub minutes: f64,
    /// Preset or config file.
    pub config: String,
    /// Rooms to generate; 20% of them are held out for evaluation.
    pub scenes: usize,
    /// Views per generated scene.
    pub views: usize,
    /// Seed of the data and the run.
    pub seed: u64,
    /// Fixed number of steps instead of the time-budget estimate.
    pub steps: Option<u64>,
}

impl Default for DemoOptions {
    fn default() -> Self {
        Self {
            out: PathBuf::from("demo-out"),
            minutes: 15.0,
            config: "small".into(),
            scenes: 40,
            views: 40,
            seed: 0,
            steps: None,
        }
    }
}

/// What the demo reports on the way.
pub enum DemoEvent<'a> {
    /// A phase starts.
    Phase(&'a str),
    /// A training event.
    Train(Event<'a>),
}

/// What the demo produced.
#[derive(Clone, Debug)]
pub struct DemoSummary {
    /// mAP@0.25 and mAP@0.5 on the held-out scenes.
    pub map: [f64; 2],
    /// Mean novel-view PSNR and depth RMSE, with a NeRF branch.
    pub novel_view: Option<(f64, f64)>,
    /// The report (Markdown).
    pub report: PathBuf,
    /// Steps trained.
    pub steps: u64,
    /// Steps planned (more than `steps` when the time budget stopped training early).
    pub planned_steps: u64,
    /// Seconds in total.
    pub seconds: f64,
}

/// Steps the demo trains in a throwaway run to time the training loop before it plans.
pub const CALIBRATION_STEPS: u64 = 16;
/// The first steps of a run that the pace leaves out (page faults, the allocator's first blocks).
const WARM_UP_STEPS: usize = 4;

/// The wall time between consecutive steps of a training run, as its events arrive: everything the loop does
/// (waiting for the prefetched scene, the step, the log line, checkpoints) counts.
#[derive(Default)]
struct StepPace {
    last: Option<Instant>,
    intervals: Vec<f64>,
}

impl StepPace {
    fn see(&mut self, e: &Event) {
        if let Event::Step(_) = e {
            let now = Instant::now();
            if let Some(t) = self.last {
                self.intervals.push((now - t).as_secs_f64());
            }
            self.last = Some(now);
        }
    }
    /// Mean seconds per step after the warm-up (all intervals when there are few).
    fn mean(&self) -> f64 {
        let v = if self.intervals.len() > 2 * WARM_UP_STEPS {
            &self.intervals[WARM_UP_STEPS..]
        } else {
            &self.intervals[..]
        };
        v.iter().sum::<f64>() / v.len().max(1) as f64
    }
}

/// Seconds per step of the training loop itself on this machine: `cfg` trained for [`CALIBRATION_STEPS`] steps
/// in a throwaway run under `dir` (removed afterwards), the mean interval between its steps after the warm-up.
/// Planning from the loop, not from a step timed alone, keeps planned and trained steps together (a lone step
/// missed the prefetch thread's share of the cores and ran 10% faster than the loop on two hosts).
pub fn loop_step_seconds(cfg: &Config, data: &Path, seed: u64, dir: &Path) -> Result<f64> {
    let _ = std::fs::remove_dir_all(dir);
    let opts = TrainOptions::new(
        cfg.clone(),
        data,
        dir,
        Length::Steps(CALIBRATION_STEPS),
        seed,
    );
    let mut pace = StepPace::default();
    train::<f32>(&opts, &mut |e| pace.see(&e))?;
    let _ = std::fs::remove_dir_all(dir);
    Ok(pace.mean())
}

/// Seconds per training step of `cfg` on this machine: a throwaway model on one prepared scene (in training the
/// next scene is prepared on a background thread meanwhile), the fastest of three steps after a warm-up step
/// (a fresh process's first steps also pay for page faults; a deadline covers optimism).
pub fn step_seconds(cfg: &Config, data: &Path) -> Result<f64> {
    let scenes = load_split(data, "train", Layout::Scannet)?;
    let (det, store) = Detector::new::<f32>(cfg, 1);
    let batch = crate::data::pipeline::prepare(&scenes[0], &cfg.data, 1, true)?;
    let mut times = Vec::new();
    for _ in 0..4 {
        let t = Instant::now();
        let ctx = Ctx::new(&store, true);
        let out = det.forward(&ctx, &batch);
        out.total_loss().backward();
        store.zero_grad();
        times.push(t.elapsed().as_secs_f64());
    }
    Ok(times[1..].iter().copied().fold(f64::INFINITY, f64::min))
}

/// Runs the demo: rooms, a speed measurement that sizes the schedule to the budget, training, the held-out
/// evaluation, the pictures and the report.
pub fn run(opts: &DemoOptions, on_event: &mut dyn FnMut(DemoEvent)) -> Result<DemoSummary> {
    let t0 = Instant::now();
    let budget = opts.minutes * 60.0;
    if budget.is_nan() || budget <= 0.0 {
        return Err(Error::msg("--minutes must be positive"));
    }
    if opts.scenes < 2 {
        return Err(Error::msg(
            "the demo needs at least 2 scenes (train and val)",
        ));
    }
    let mut cfg = Config::load(&opts.config)?;
    std::fs::create_dir_all(&opts.out)
        .map_err(|e| Error::at(&opts.out, format!("cannot create output folder: {e}")))?;
    let data = opts.out.join("data");
    let run_dir = opts.out.join("run");
    if run_dir.join("checkpoints").is_dir() {
        std::fs::remove_dir_all(&run_dir)
            .map_err(|e| Error::at(&run_dir, format!("cannot clear the previous demo run: {e}")))?;
    }

    on_event(DemoEvent::Phase("generating synthetic rooms"));
    let made = generate_rooms(opts, &cfg, &data)?;
    let n_val = made.iter().filter(|s| s.split == "val").count();
    let n_train = made.len() - n_val;

    on_event(DemoEvent::Phase("measuring the training loop's speed"));
    let sps = loop_step_seconds(&cfg, &data, opts.seed, &opts.out.join("calibration"))?;
    let (steps, train_end) =
        plan_steps(opts, &cfg, sps, n_val, budget - t0.elapsed().as_secs_f64());
    cfg.train.fit_repeat(steps, n_train);

    on_event(DemoEvent::Phase("training"));
    let topts = TrainOptions {
        deadline: opts
            .steps
            .is_none()
            .then(|| Instant::now() + std::time::Duration::from_secs_f64(train_end)),
        ..TrainOptions::new(
            cfg.clone(),
            &data,
            &run_dir,
            Length::Steps(steps),
            opts.seed,
        )
    };
    let mut pace = StepPace::default();
    let summary = train::<f32>(&topts, &mut |e| {
        pace.see(&e);
        on_event(DemoEvent::Train(e))
    })?;

    on_event(DemoEvent::Phase("evaluating on the held-out rooms"));
    let ev = evaluate(opts, &summary.checkpoint, &data)?;

    on_event(DemoEvent::Phase("drawing"));
    let pictures = draw(opts, &ev)?;
    let seconds = t0.elapsed().as_secs_f64();
    let facts = RunFacts {
        cfg: &cfg,
        steps,
        trained: &summary,
        n_train,
        sps,
        loop_sps: pace.mean(),
        seconds,
    };
    let report = write_report(opts, &facts, &ev, &pictures)?;
    crate::data::io::write_atomic(&run_dir.join("config.toml"), cfg.to_toml().as_bytes())?;
    Ok(DemoSummary {
        map: [ev.result.map[0], ev.result.map[1]],
        novel_view: pictures.novel_view,
        report,
        steps: summary.steps,
        planned_steps: steps,
        seconds,
    })
}

/// The demo's rooms in the ScanNet layout, 20% of them in `val`, at the config's image size.
fn generate_rooms(
    opts: &DemoOptions,
    cfg: &Config,
    data: &Path,
) -> Result<Vec<crate::data::synth::SynthScene>> {
    let [w, h] = cfg.data.image_size;
    let synth = SynthOptions {
        scenes: opts.scenes,
        views: opts.views,
        seed: opts.seed,
        width: w,
        height: h,
        layout: Layout::Scannet,
        splits: vec!["train".into(), "val".into()],
    };
    let _ = std::fs::remove_dir_all(data);
    generate(data, &synth, &|_, _| {})
}

/// Steps to train and the seconds from now at which training must stop, given `left` seconds of the budget
/// and `sps` seconds per step of the training loop: time is kept for the final evaluation and the pictures
/// (forward passes over the held-out rooms), with 3% slack for a loop a little slower than its first steps;
/// the deadline stops training cleanly if it still runs over. `--steps` overrides.
fn plan_steps(opts: &DemoOptions, cfg: &Config, sps: f64, n_val: usize, left: f64) -> (u64, f64) {
    let renders = if cfg.nerf.is_some() {
        3.0 * sps * 4.0
    } else {
        0.0
    };
    let reserve = 20.0 + n_val as f64 * sps * 2.0 + renders;
    let train_time = (left - reserve).max(60.0);
    let steps = opts
        .steps
        .unwrap_or_else(|| ((train_time / (sps * 1.03)).floor() as u64).max(20));
    (steps, train_time)
}

/// The trained model's results on the held-out rooms.
struct Evaluation {
    det: Detector,
    ck: crate::train::checkpoint::Checkpoint<f32>,
    val: Vec<Arc<crate::data::Scene>>,
    preds: Vec<crate::eval::detect::ScenePrediction>,
    result: crate::eval::map::MapResult,
    table: String,
}

/// Loads the final checkpoint, predicts every held-out room, scores it, and writes `metrics.txt`,
/// `metrics.json` and `predictions.json`.
fn evaluate(opts: &DemoOptions, checkpoint: &Path, data: &Path) -> Result<Evaluation> {
    let ck = crate::train::checkpoint::load::<f32>(checkpoint)?;
    let (det, _) = Detector::new::<f32>(&ck.config, 0);
    let val = load_split(data, "val", Layout::Scannet)?;
    let preds = predict_scenes(&det, &ck.store, &val, &mut |_, _| {})?;
    let result = score(&preds, &val);
    let classes = &val[0].classes;
    let table = format_table(&result, classes);
    let write = |name: &str, text: &str| {
        crate::data::io::write_atomic(&opts.out.join(name), text.as_bytes())
    };
    write("metrics.txt", &table)?;
    write(
        "metrics.json",
        &serde_json::to_string_pretty(&to_json(&result, classes)).expect("json"),
    )?;
    write(
        "predictions.json",
        &serde_json::to_string_pretty(&preds).expect("json"),
    )?;
    Ok(Evaluation {
        det,
        ck,
        val,
        preds,
        result,
        table,
    })
}

/// The pictures of the report and the novel-view scores.
struct Pictures {
    detections: Vec<PathBuf>,
    renders: Vec<PathBuf>,
    novel_view: Option<(f64, f64)>,
}

/// Detections drawn on six views of the first three held-out rooms, and NeRF renders of their target views.
fn draw(opts: &DemoOptions, ev: &Evaluation) -> Result<Pictures> {
    let mut detections = Vec::new();
    for (p, s) in ev.preds.iter().zip(&ev.val).take(3) {
        let frames: Vec<usize> = (0..6).map(|i| i * s.frames.len() / 6).collect();
        let cv = crate::viz::preview::detection_sheet(s, &frames, &p.detections, 0.3)?;
        let path = opts.out.join(format!("detections_{}.png", s.name));
        cv.save_png(&path)?;
        detections.push(path);
    }
    let shown = &ev.val[..ev.val.len().min(3)];
    let views = crate::eval::detect::render_scenes(&ev.det, &ev.ck.store, shown)?;
    let mut renders = Vec::new();
    for (scene, frame, v) in &views {
        let path = opts.out.join(format!("render_{scene}.png"));
        crate::viz::render_sheet(v, &format!("{scene} frame {frame}")).save_png(&path)?;
        renders.push(path);
    }
    Ok(Pictures {
        detections,
        renders,
        novel_view: crate::eval::detect::render_scores(&views),
    })
}

/// What the report says about the run.
struct RunFacts<'a> {
    cfg: &'a Config,
    steps: u64,
    trained: &'a crate::train::trainer::TrainSummary,
    n_train: usize,
    sps: f64,
    loop_sps: f64,
    seconds: f64,
}

/// Writes `report.md`: the run, how to repeat it, the held-out mAP table, the loss curve and the pictures.
fn write_report(
    opts: &DemoOptions,
    f: &RunFacts,
    ev: &Evaluation,
    pictures: &Pictures,
) -> Result<PathBuf> {
    let report = opts.out.join("report.md");
    let rel = |p: &Path| p.strip_prefix(&opts.out).unwrap_or(p).display().to_string();
    let stopped = if f.trained.stopped_at_deadline {
        format!(
            " (of {} planned: the time budget stopped training early)",
            f.steps
        )
    } else {
        String::new()
    };
    let [w, h] = f.cfg.data.image_size;
    let (map, mar) = (&ev.result.map, &ev.result.mar);
    let mut md = format!(
        "# go-n3rdet demo\n\n`{}` trained from scratch for {} steps{} on {} synthetic rooms ({} views each, {}x{}), \
         evaluated on {} held-out rooms. Total time {:.1} min (training {:.1} min), {} threads. Planned {} \
         steps from {:.3} s/step over {} steps of the training loop timed first; trained {} at {:.3} s/step.\n\n\
         Repeat this training exactly with (from this folder)\n\n    go-n3rdet train --config run/config.toml --data data --out run2 --steps {} --seed {} --no-val\n\n\
         ## Held-out mAP\n\nmAP@0.25 = **{:.4}**, mAP@0.5 = **{:.4}** (mAR {:.4} / {:.4})\n\n```\n{}```\n\n\
         ## Loss curve\n\n![loss]({})\n\n## Detections (coloured; GT in white)\n\n",
        f.cfg.name,
        f.trained.steps,
        stopped,
        f.n_train,
        opts.views,
        w,
        h,
        ev.val.len(),
        f.seconds / 60.0,
        f.trained.seconds / 60.0,
        rayon::current_num_threads(),
        f.steps,
        f.sps,
        CALIBRATION_STEPS,
        f.trained.steps,
        f.loop_sps,
        f.trained.steps,
        opts.seed,
        map[0],
        map[1],
        mar[0],
        mar[1],
        ev.table,
        rel(&opts.out.join("run").join("loss.png")),
    );
    for p in &pictures.detections {
        md.push_str(&format!("![detections]({})\n\n", rel(p)));
    }
    match pictures.novel_view {
        Some((psnr, rmse)) => {
            md.push_str(&format!(
                "## NeRF renders (held-out target views)\n\nMean PSNR {psnr:.2} dB, depth RMSE {rmse:.3} m \
                 (ground truth, rendering, GT depth, rendered depth):\n\n"
            ));
            for p in &pictures.renders {
                md.push_str(&format!("![render]({})\n\n", rel(p)));
            }
        }
        None => md.push_str("## NeRF renders\n\nThis config has no NeRF branch.\n"),
    }
    crate::data::io::write_atomic(&report, md.as_bytes())?;
    Ok(report)
}
