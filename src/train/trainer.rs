//! The training loop (docs/reference.md, "Optimiser", "Schedule"): RepeatDataset-style epochs over the train split
//! in a seeded order,
//! seeded view sampling, one scene per step, AdamW + clipping + MultiStepLR by epoch, a JSONL log of every loss
//! term, a loss-curve PNG, checkpoints, validation mAP at epoch ends, and `resume` that continues bit for bit.
//!
//! Run directory: `manifest.json` (config, seed, data, dtype, the epoch seeds), `log.jsonl` (one line per step),
//! `val.jsonl` (one line per validation), `loss.png`, `checkpoints/step-NNNNNNN.safetensors`.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use crate::config::Config;
use crate::data::pipeline::{Prefetcher, ViewBatch};
use crate::data::{Layout, Scene};
use crate::error::{Error, Result};
use crate::eval::map::MapResult;
use crate::model::detector::Detector;
use crate::nn::{Ctx, ParamStore};
use crate::tensor::{Float, SeededRng};
use crate::train::checkpoint::{self, RunState};
use crate::train::optim::{AdamW, AdamWConfig, clip_grad_norm, multistep_lr};

/// How long to train.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Length {
    /// The config's `train.epochs`.
    Config,
    /// A number of epochs.
    Epochs(usize),
    /// A number of optimiser steps (the schedule still counts epochs of `n_train · repeat` steps).
    Steps(u64),
}

/// What to train on and where to write.
#[derive(Clone, Debug)]
pub struct TrainOptions {
    /// Model and optimiser config.
    pub config: Config,
    /// Data root.
    pub data: PathBuf,
    /// Its layout.
    pub layout: Layout,
    /// Run directory.
    pub out: PathBuf,
    /// Length.
    pub length: Length,
    /// Seed of initialisation, order and view sampling.
    pub seed: u64,
    /// Continue from the newest checkpoint in `out`.
    pub resume: bool,
    /// Also checkpoint every N steps (0: only at epoch ends and at the end).
    pub checkpoint_every: u64,
    /// Validate on the val split at epoch ends when it exists.
    pub validate: bool,
    /// ImageNet backbone weights (torchvision names) to start from.
    pub backbone_weights: Option<PathBuf>,
    /// A checkpoint or weights file under our names to start from (`train --init`): every entry it has is
    /// loaded by name, the rest keep their seeded initialisation (reported, and written to `init.json`).
    pub init: Option<PathBuf>,
    /// Stop cleanly (checkpoint, plot) after this step even if the length is not reached (for tests of resume).
    pub stop_after: Option<u64>,
    /// Stop cleanly after the first step that ends past this instant (the demo's time budget).
    pub deadline: Option<Instant>,
    /// Drop frames that fail the screening before step 1 (with a warning each) instead of stopping.
    pub skip_bad_frames: bool,
}

impl TrainOptions {
    /// A run of `config` for `length` on the ScanNet-layout data at `data` into `out` with `seed`, and the
    /// defaults of `train` without flags: a fresh start (no resume, no initial weights), checkpoints at epoch
    /// ends and at the end, no validation, no deadline, bad frames stopping the run.
    pub fn new(config: Config, data: &Path, out: &Path, length: Length, seed: u64) -> Self {
        Self {
            config,
            data: data.to_path_buf(),
            layout: Layout::Scannet,
            out: out.to_path_buf(),
            length,
            seed,
            resume: false,
            checkpoint_every: 0,
            validate: false,
            backbone_weights: None,
            init: None,
            stop_after: None,
            deadline: None,
            skip_bad_frames: false,
        }
    }
}

/// Progress after each step.
#[derive(Clone, Debug)]
pub struct StepReport {
    /// Steps done.
    pub step: u64,
    /// Total steps of the run.
    pub total: u64,
    /// Epoch of the step.
    pub epoch: usize,
    /// Base learning rate used.
    pub lr: f64,
    /// Named loss values.
    pub losses: Vec<(String, f64)>,
    /// Gradient norm before clipping.
    pub grad_norm: f64,
    /// Seconds of this step.
    pub seconds: f64,
}

/// Events reported to the caller.
pub enum Event<'a> {
    /// Training starts (steps already done, total steps).
    Start(u64, u64),
    /// A step finished.
    Step(&'a StepReport),
    /// Validation finished.
    Validation(usize, &'a MapResult),
    /// A checkpoint was written.
    Checkpoint(&'a Path),
    /// Something was skipped or looks off (a dropped frame, box or scene); training goes on.
    Warning(&'a str),
    /// Something the user should know that is not a problem (what `--init` loaded).
    Note(&'a str),
}

/// What a run ends with.
#[derive(Clone, Debug)]
pub struct TrainSummary {
    /// Steps done.
    pub steps: u64,
    /// The last checkpoint.
    pub checkpoint: PathBuf,
    /// The last validation, if any.
    pub last_val: Option<MapResult>,
    /// Seconds spent in this invocation.
    pub seconds: f64,
    /// True when the deadline stopped the run before its length.
    pub stopped_at_deadline: bool,
}

/// One epoch's order: (scene index, pipeline seed) per step.
pub fn epoch_plan(n_scenes: usize, repeat: usize, rng: &mut SeededRng) -> Vec<(usize, u64)> {
    let mut order: Vec<usize> = (0..n_scenes * repeat).map(|i| i % n_scenes).collect();
    rng.shuffle(&mut order);
    order.into_iter().map(|s| (s, rng.next_u64())).collect()
}

fn total_steps(opts: &TrainOptions, steps_per_epoch: u64) -> u64 {
    match opts.length {
        Length::Config => opts.config.train.epochs as u64 * steps_per_epoch,
        Length::Epochs(e) => e as u64 * steps_per_epoch,
        Length::Steps(n) => n,
    }
}

/// The JSONL log lines up to and including `step` (the rest belonged to an interrupted run).
fn truncate_log(path: &Path, step: u64) -> Result<()> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(());
    };
    let kept: String = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<serde_json::Value>(l)
                .ok()
                .and_then(|v| v["step"].as_u64())
                .is_some_and(|s| s <= step)
        })
        .map(|l| format!("{l}\n"))
        .collect();
    crate::data::io::write_atomic(path, kept.as_bytes())
}

fn append_line(path: &Path, v: &serde_json::Value) -> Result<()> {
    use std::io::Write;
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(|e| Error::at(path, format!("cannot open log: {e}")))?;
    writeln!(f, "{v}").map_err(|e| Error::at(path, format!("cannot write log: {e}")))
}

/// Named (x, y) series, as drawn by [`crate::viz::plot::line_plot`].
pub type Series = Vec<(String, Vec<(f64, f64)>)>;

/// Reads the loss series of a JSONL log: (term name, [(step, value)]), terms in first-seen order.
pub fn read_log_series(path: &Path) -> Result<Series> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| Error::at(path, format!("cannot read log: {e}")))?;
    let mut series: Series = Vec::new();
    for line in text.lines() {
        let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else {
            continue;
        };
        let (Some(step), Some(losses)) = (v["step"].as_f64(), v["losses"].as_object()) else {
            continue;
        };
        for (k, val) in losses {
            let Some(y) = val.as_f64() else { continue };
            match series.iter_mut().find(|s| &s.0 == k) {
                Some(s) => s.1.push((step, y)),
                None => series.push((k.clone(), vec![(step, y)])),
            }
        }
    }
    Ok(series)
}

/// Draws the loss curves of a run's log into `loss.png` beside it.
pub fn plot_losses(run: &Path) -> Result<PathBuf> {
    let series = read_log_series(&run.join("log.jsonl"))?;
    let png = run.join("loss.png");
    crate::viz::plot::line_plot(&series, "training loss (EMA 0.9)", 0.9).save_png(&png)?;
    Ok(png)
}

/// Reads the scenes of a split, sharing them between threads.
pub fn load_split(root: &Path, split: &str, layout: Layout) -> Result<Vec<Arc<Scene>>> {
    let scenes = crate::data::read_split_scenes(root, split, layout)?;
    Ok(scenes.into_iter().map(Arc::new).collect())
}

/// Reads a split and screens its frames before step 1 (`data::check::screen_frames`): a bad frame stops the
/// run here, named, unless `skip_bad_frames` drops it with a warning. The reader's own warnings are passed on.
fn screened_split(
    opts: &TrainOptions,
    split: &str,
    on_event: &mut dyn FnMut(Event),
) -> Result<Vec<Arc<Scene>>> {
    let scenes = crate::data::read_split_scenes(&opts.data, split, opts.layout)?;
    for w in scenes.iter().flat_map(|s| &s.warnings) {
        on_event(Event::Warning(w));
    }
    let (scenes, warnings) = crate::data::check::screen_frames(scenes, opts.skip_bad_frames)
        .map_err(|e| {
            Error::msg(format!(
                "{split} split of {}: {}",
                opts.data.display(),
                e.message
            ))
        })?;
    for w in &warnings {
        on_event(Event::Warning(w));
    }
    Ok(scenes.into_iter().map(Arc::new).collect())
}

/// Validation mAP of the current parameters on `scenes`.
pub fn validate<T: Float>(
    det: &Detector,
    store: &ParamStore<T>,
    scenes: &[Arc<Scene>],
) -> Result<MapResult> {
    let preds = crate::eval::detect::predict_scenes(det, store, scenes, &mut |_, _| {})?;
    Ok(crate::eval::detect::score(&preds, scenes))
}

/// Trains (or resumes) a run. Every step is reported through `on_event`.
pub fn train<T: Float>(
    opts: &TrainOptions,
    on_event: &mut dyn FnMut(Event),
) -> Result<TrainSummary> {
    let t0 = Instant::now();
    let (train_scenes, val_scenes) = training_scenes(opts, on_event)?;
    let ckpt_dir = opts.out.join("checkpoints");
    std::fs::create_dir_all(&ckpt_dir)
        .map_err(|e| Error::at(&ckpt_dir, format!("cannot create run directory: {e}")))?;
    let log_path = opts.out.join("log.jsonl");
    let val_path = opts.out.join("val.jsonl");

    let (cfg, mut store, mut opt, mut state, init) =
        initial_state::<T>(opts, &ckpt_dir, &log_path, &val_path)?;
    if let Some(r) = &init {
        let text = serde_json::to_string_pretty(r).expect("the init report serialises");
        crate::data::io::write_atomic(&opts.out.join("init.json"), text.as_bytes())?;
        on_event(Event::Note(&init_note(r)));
    }
    let (det, _) = Detector::new::<T>(&cfg, 0);
    let tc = cfg.train.clone();
    let spe = (train_scenes.len() * tc.repeat) as u64;
    let total = total_steps(opts, spe);
    write_manifest(opts, T::NAME, &cfg, &train_scenes, spe, total)?;
    on_event(Event::Start(state.step, total));

    let mut last_ckpt: Option<PathBuf> = checkpoint::list(&ckpt_dir).last().map(|c| c.1.clone());
    let mut last_val = None;
    let mut stop = opts.stop_after.unwrap_or(u64::MAX).min(total);
    let mut stopped_at_deadline = false;
    let save = |store: &ParamStore<T>, opt: &AdamW<T>, state: &RunState| -> Result<PathBuf> {
        let p = ckpt_dir.join(checkpoint::file_name(state.step));
        checkpoint::save(&p, &cfg, store, opt, state)?;
        checkpoint::prune(&ckpt_dir, tc.keep_checkpoints)?;
        Ok(p)
    };
    while state.step < stop {
        let mut epoch_rng = SeededRng::from_state(&state.data_rng);
        let plan = epoch_plan(train_scenes.len(), tc.repeat, &mut epoch_rng);
        let first = (state.step - state.epoch as u64 * spe) as usize;
        let last = ((stop - state.epoch as u64 * spe) as usize).min(plan.len());
        let jobs = plan[first..last]
            .iter()
            .map(|&(s, seed)| (train_scenes[s].clone(), seed))
            .collect();
        let lr = multistep_lr(tc.lr, state.epoch, &tc.milestones, tc.gamma);
        for batch in Prefetcher::new(jobs, cfg.data.clone(), true) {
            let batch = match batch {
                Ok(b) => b,
                Err(e) => {
                    // a file that passed the screening failed now (changed on disk): keep every completed step
                    let here = ckpt_dir.join(checkpoint::file_name(state.step));
                    let p = match last_ckpt {
                        Some(p) if p == here => p,
                        _ => save(&store, &opt, &state)?,
                    };
                    return Err(bad_batch_error(&e, state.step, &p));
                }
            };
            let ts = Instant::now();
            let (losses, grad_norm) = optimizer_step(
                &det,
                &mut store,
                &mut opt,
                &batch,
                (state.step, lr),
                tc.grad_clip,
            )
            .map_err(|e| {
                let kept = last_ckpt
                    .as_ref()
                    .map_or("none yet".to_string(), |p| p.display().to_string());
                Error::msg(format!(
                    "step {}: {e}; training stopped. Last good checkpoint: {kept}",
                    state.step + 1
                ))
            })?;
            state.step += 1;
            let report = StepReport {
                step: state.step,
                total,
                epoch: state.epoch,
                lr,
                losses,
                grad_norm,
                seconds: ts.elapsed().as_secs_f64(),
            };
            append_line(&log_path, &step_json(&report))?;
            on_event(Event::Step(&report));
            let epoch_done = state.step == (state.epoch as u64 + 1) * spe;
            if epoch_done {
                state.epoch += 1;
                state.data_rng = epoch_rng.state();
                if !val_scenes.is_empty() {
                    let r = validate_and_log(&det, &store, &val_scenes, &val_path, &state)?;
                    on_event(Event::Validation(state.epoch, &r));
                    last_val = Some(r);
                }
            }
            if opts.deadline.is_some_and(|d| Instant::now() >= d) && state.step < stop {
                stop = state.step;
                stopped_at_deadline = true;
            }
            let periodic = opts.checkpoint_every > 0 && state.step % opts.checkpoint_every == 0;
            if epoch_done || periodic || state.step == stop {
                let p = save(&store, &opt, &state)?;
                on_event(Event::Checkpoint(&p));
                last_ckpt = Some(p);
            }
            if state.step >= stop {
                break;
            }
        }
    }
    if last_ckpt.is_none() {
        last_ckpt = Some(save(&store, &opt, &state)?);
    }
    if log_path.exists() {
        plot_losses(&opts.out)?;
    }
    Ok(TrainSummary {
        steps: state.step,
        checkpoint: last_ckpt.expect("a checkpoint exists"),
        last_val,
        seconds: t0.elapsed().as_secs_f64(),
        stopped_at_deadline,
    })
}

/// Loaded scenes, shared with the prefetch thread.
type Scenes = Vec<Arc<Scene>>;

/// The screened train split and, when validating, the screened val split (empty if there is none); warns when
/// training scenes of a NeRF config have frames without depth.
fn training_scenes(
    opts: &TrainOptions,
    on_event: &mut dyn FnMut(Event),
) -> Result<(Scenes, Scenes)> {
    let train_scenes = screened_split(opts, "train", on_event)?;
    let val_scenes = if opts.validate {
        match crate::data::split_scene_ids(&opts.data, "val", opts.layout) {
            Ok(ids) if !ids.is_empty() => screened_split(opts, "val", on_event)?,
            _ => Vec::new(),
        }
    } else {
        Vec::new()
    };
    if opts.config.nerf.is_some() {
        let without: Vec<&str> = train_scenes
            .iter()
            .filter(|s| s.frames.iter().any(|f| f.depth_path.is_none()))
            .map(|s| s.name.as_str())
            .collect();
        if !without.is_empty() {
            on_event(Event::Warning(&format!(
                "{} of {} training scenes have frames without a depth map ({}{}): their NeRF rays are drawn \
                 from every pixel and train the photometric loss L_c only (no depth loss L_d)",
                without.len(),
                train_scenes.len(),
                without[..without.len().min(3)].join(", "),
                if without.len() > 3 { ", ..." } else { "" }
            )));
        }
    }
    Ok((train_scenes, val_scenes))
}

/// One line saying what `--init` loaded and what starts from its seeded initialisation.
fn init_note(r: &crate::nn::weights::InitReport) -> String {
    let mut groups: Vec<&str> = r
        .missing
        .iter()
        .map(|n| n.split('.').next().unwrap_or(n))
        .collect();
    groups.dedup();
    format!(
        "initialised {} tensors from {}; {} start from their seeded init{}{}",
        r.loaded,
        r.path,
        r.missing.len(),
        if groups.is_empty() {
            String::new()
        } else {
            format!(" ({})", groups.join(", "))
        },
        if r.unused.is_empty() {
            String::new()
        } else {
            format!(
                "; {} tensors of the file are not in this model",
                r.unused.len()
            )
        }
    )
}

/// The state a run starts from: config, parameters, optimiser, counters, and what `--init` loaded.
type Initial<T> = (
    Config,
    ParamStore<T>,
    AdamW<T>,
    RunState,
    Option<crate::nn::weights::InitReport>,
);

/// The run's config, parameters, optimiser and counters: from the newest checkpoint with `--resume` (the logs
/// cut back to its step), fresh otherwise (logs removed; `--init` loaded by name). Refuses a fresh start over
/// existing checkpoints and a resume without one.
fn initial_state<T: Float>(
    opts: &TrainOptions,
    ckpt_dir: &Path,
    log_path: &Path,
    val_path: &Path,
) -> Result<Initial<T>> {
    Ok(match checkpoint::list(ckpt_dir).last() {
        Some((_, path)) if opts.resume => {
            let ck = checkpoint::load::<T>(path)?;
            if ck.dtype != T::NAME {
                return Err(Error::at(
                    path,
                    format!("checkpoint is {}, the run asks for {}", ck.dtype, T::NAME),
                ));
            }
            let opt = ck.optimizer(AdamWConfig::from_train(&ck.config.train), path)?;
            truncate_log(log_path, ck.state.step)?;
            truncate_log(val_path, ck.state.step)?;
            (ck.config, ck.store, opt, ck.state, None)
        }
        Some((_, path)) if !opts.resume => {
            return Err(Error::at(
                path.parent().unwrap_or(path),
                "run directory already has checkpoints: pass --resume to continue, or choose a new --out",
            ));
        }
        None if opts.resume => {
            return Err(Error::at(
                ckpt_dir,
                "--resume: there is no checkpoint here to continue from (leave out --resume to start a new run)",
            ));
        }
        _ => {
            let cfg = opts.config.clone();
            let (_, mut store) = Detector::new::<T>(&cfg, opts.seed);
            if let Some(w) = &opts.backbone_weights {
                Detector::load_backbone_weights(&mut store, w)?;
            }
            let init = match &opts.init {
                Some(p) => Some(crate::nn::weights::load_by_name(&mut store, p)?),
                None => None,
            };
            let opt = AdamW::new(AdamWConfig::from_train(&cfg.train), &store);
            let state = RunState {
                step: 0,
                epoch: 0,
                seed: opts.seed,
                data_rng: SeededRng::new(opts.seed ^ 0xda7a_5eed).state(),
            };
            for p in [log_path, val_path] {
                let _ = std::fs::remove_file(p);
            }
            (cfg, store, opt, state, init)
        }
    })
}

/// Validates on `val` after an epoch and appends the result to `val.jsonl`.
fn validate_and_log<T: Float>(
    det: &Detector,
    store: &ParamStore<T>,
    val: &[Arc<Scene>],
    val_path: &Path,
    state: &RunState,
) -> Result<MapResult> {
    let r = validate(det, store, val)?;
    append_line(
        val_path,
        &serde_json::json!({"step": state.step, "epoch": state.epoch, "mAP": r.map, "mAR": r.mar}),
    )?;
    Ok(r)
}

/// The error of a batch that failed after `done` completed steps, whose state is kept in `checkpoint`.
fn bad_batch_error(e: &Error, done: u64, checkpoint: &Path) -> Error {
    Error::msg(format!(
        "step {}: {e}\ntraining stopped; the {done} completed step(s) are in {}: fix or remove the file, then \
         continue with --resume",
        done + 1,
        checkpoint.display()
    ))
}

/// One optimiser step on `batch` at (0-based step, learning rate) `at`: forward, backward, BN buffer updates,
/// gradient-norm clipping (`grad_clip` ≤ 0: measured only), AdamW. Returns the loss terms and the gradient norm
/// before clipping; a non-finite loss is an error before anything is updated.
fn optimizer_step<T: Float>(
    det: &Detector,
    store: &mut ParamStore<T>,
    opt: &mut AdamW<T>,
    batch: &ViewBatch,
    at: (u64, f64),
    grad_clip: f64,
) -> Result<(Vec<(String, f64)>, f64)> {
    let (step, lr) = at;
    let ctx = Ctx::new(store, true).at_step(step);
    let out = det.forward(&ctx, batch);
    let losses: Vec<(String, f64)> = out
        .losses
        .iter()
        .map(|(n, l)| (n.clone(), l.item().as_f64()))
        .collect();
    if let Some((name, v)) = losses.iter().find(|(_, v)| !v.is_finite()) {
        return Err(Error::msg(format!(
            "loss {name} is {v} (scene {})",
            batch.scene
        )));
    }
    out.total_loss().backward();
    drop(out);
    let updates = ctx.buffer_updates.into_inner();
    for (n, v) in updates {
        store.set(&n, v)?;
    }
    let grad_norm = if grad_clip > 0.0 {
        clip_grad_norm(store, grad_clip)
    } else {
        clip_grad_norm(store, f64::INFINITY)
    };
    opt.step(store, lr);
    store.zero_grad();
    Ok((losses, grad_norm))
}

fn step_json(r: &StepReport) -> serde_json::Value {
    let losses: serde_json::Map<String, serde_json::Value> = r
        .losses
        .iter()
        .map(|(n, v)| (n.clone(), serde_json::json!(v)))
        .chain(std::iter::once((
            "total".to_string(),
            serde_json::json!(r.losses.iter().map(|l| l.1).sum::<f64>()),
        )))
        .collect();
    serde_json::json!({
        "step": r.step, "epoch": r.epoch, "lr": r.lr, "grad_norm": r.grad_norm,
        "seconds": r.seconds, "losses": losses,
    })
}

fn write_manifest(
    opts: &TrainOptions,
    dtype: &str,
    cfg: &Config,
    train_scenes: &[Arc<Scene>],
    spe: u64,
    total: u64,
) -> Result<()> {
    let m = serde_json::json!({
        "format": "go-n3rdet-run-1",
        "version": env!("CARGO_PKG_VERSION"),
        "seed": opts.seed,
        "data_rng_seed": opts.seed ^ 0xda7a_5eed,
        "init_seed": opts.seed,
        "dtype": dtype,
        "data": opts.data.display().to_string(),
        "layout": opts.layout,
        "train_scenes": train_scenes.iter().map(|s| s.name.clone()).collect::<Vec<_>>(),
        "steps_per_epoch": spe,
        "total_steps": total,
        "threads": rayon::current_num_threads(),
        "config": cfg.to_toml(),
    });
    let text = serde_json::to_string_pretty(&m).expect("manifest serialises");
    crate::data::io::write_atomic(&opts.out.join("manifest.json"), text.as_bytes())
}
