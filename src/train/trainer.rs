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
use crate::nn::ParamStore;
use crate::tensor::{Float, SeededRng};
use crate::train::checkpoint::{self, RunState};
use crate::train::collective::{Collective, Single, Traffic, agree, fnv1a};
use crate::train::optim::{AdamW, AdamWConfig, multistep_lr};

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
    /// What this rank exchanged in the step when several processes share it (docs/distributed.md).
    pub exchange: Option<Traffic>,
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
    validate_shared(det, store, scenes, &Single)
}

/// [`validate`] with the scenes shared by the processes of `comm`; every rank gets the result.
pub fn validate_shared<T: Float>(
    det: &Detector,
    store: &ParamStore<T>,
    scenes: &[Arc<Scene>],
    comm: &dyn Collective,
) -> Result<MapResult> {
    let preds = crate::eval::detect::predict_shared(det, store, scenes, comm, &mut |_, _| {})?;
    Ok(crate::eval::detect::score(&preds, scenes))
}

/// Trains (or resumes) a run in this process. Every step is reported through `on_event`.
pub fn train<T: Float>(
    opts: &TrainOptions,
    on_event: &mut dyn FnMut(Event),
) -> Result<TrainSummary> {
    train_on::<T>(opts, &Single, on_event)
}

/// Steps between the ranks' checks that their weights agree (docs/distributed.md).
pub const AGREE_EVERY: u64 = 50;

/// Trains (or resumes) a run whose batches the processes of `comm` share (docs/distributed.md): rank r runs
/// scenes r·b .. (r+1)·b of every batch of B = ranks · b scenes, and every rank applies the same update. Rank 0
/// alone writes the run directory. The result is bit-identical at every rank count that divides B.
pub fn train_on<T: Float>(
    opts: &TrainOptions,
    comm: &dyn Collective,
    on_event: &mut dyn FnMut(Event),
) -> Result<TrainSummary> {
    let t0 = Instant::now();
    let root = comm.is_root();
    let (train_scenes, val_scenes) = training_scenes(opts, on_event)?;
    let [ckpt_dir, log_path, val_path] = run_files(&opts.out, root)?;
    let (cfg, mut store, mut opt, mut state, init) =
        initial_state::<T>(opts, &ckpt_dir, &log_path, &val_path, root)?;
    if let Some(r) = init.as_ref().filter(|_| root) {
        write_init_report(opts, r, on_event)?;
    }
    let (det, _) = Detector::new::<T>(&cfg, 0);
    let tc = cfg.train.clone();
    let (batch, per_rank) = (tc.batch_size, scenes_per_rank(tc.batch_size, comm)?);
    let spe = steps_per_epoch(train_scenes.len(), tc.repeat, batch)?;
    let total = total_steps(opts, spe);
    check_ranks_agree(comm, &cfg, &train_scenes, &store, state.step)?;
    if root {
        write_manifest(opts, T::NAME, &cfg, &train_scenes, spe, total)?;
    }
    on_event(Event::Start(state.step, total));

    let mut last_ckpt: Option<PathBuf> = checkpoint::list(&ckpt_dir).last().map(|c| c.1.clone());
    let mut last_val = None;
    let asked = opts.stop_after.unwrap_or(u64::MAX).min(total);
    let mut stop = asked;
    let save = |store: &ParamStore<T>, opt: &AdamW<T>, state: &RunState| -> Result<PathBuf> {
        let p = ckpt_dir.join(checkpoint::file_name(state.step));
        if root {
            checkpoint::save(&p, &cfg, store, opt, state)?;
            checkpoint::prune(&ckpt_dir, tc.keep_checkpoints)?;
        }
        Ok(p)
    };
    let mine = comm.rank() * per_rank..(comm.rank() + 1) * per_rank;
    while state.step < stop {
        let mut epoch_rng = SeededRng::from_state(&state.data_rng);
        let plan = epoch_plan(train_scenes.len(), tc.repeat, &mut epoch_rng);
        let first = state.step - state.epoch as u64 * spe;
        let last = (stop - state.epoch as u64 * spe).min(spe);
        let jobs = (first..last)
            .flat_map(|k| &plan[k as usize * batch..][mine.clone()])
            .map(|&(s, seed)| (train_scenes[s].clone(), seed))
            .collect();
        let lr = multistep_lr(tc.lr, state.epoch, &tc.milestones, tc.gamma);
        let mut local: Vec<ViewBatch> = Vec::with_capacity(per_rank);
        for prepared in Prefetcher::new(jobs, cfg.data.clone(), true) {
            match prepared {
                Ok(b) => local.push(b),
                Err(e) => {
                    // a file that passed the screening failed now (changed on disk): keep every completed step
                    let here = ckpt_dir.join(checkpoint::file_name(state.step));
                    let p = last_ckpt.filter(|p| *p == here);
                    let p = p.map_or_else(|| save(&store, &opt, &state), Ok)?;
                    return Err(bad_batch_error(&e, state.step, &p));
                }
            }
            if local.len() < per_rank {
                continue;
            }
            let (ts, tr) = (Instant::now(), comm.traffic());
            let (losses, grad_norm) = super::batch::step(
                &det,
                &mut store,
                &mut opt,
                comm,
                &local,
                (state.step, lr),
                tc.grad_clip,
            )
            .map_err(|e| step_error(&e, state.step, last_ckpt.as_deref()))?;
            local.clear();
            state.step += 1;
            let report = StepReport {
                step: state.step,
                total,
                epoch: state.epoch,
                lr,
                losses,
                grad_norm,
                seconds: ts.elapsed().as_secs_f64(),
                exchange: (comm.size() > 1).then(|| comm.traffic().since(tr)),
            };
            record_step(&log_path, root, &report, on_event)?;
            let epoch_done = state.step == (state.epoch as u64 + 1) * spe;
            if epoch_done {
                state.epoch += 1;
                state.data_rng = epoch_rng.state();
                if !val_scenes.is_empty() {
                    let r = validate_and_log(&det, &store, (&val_scenes, comm), &val_path, &state)?;
                    on_event(Event::Validation(state.epoch, &r));
                    last_val = Some(r);
                }
            }
            if deadline_passed(opts, comm) {
                stop = stop.min(state.step);
            }
            if state.step % AGREE_EVERY == 0 {
                check_ranks_agree(comm, &cfg, &train_scenes, &store, state.step)?;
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
    if root && log_path.exists() {
        plot_losses(&opts.out)?;
    }
    Ok(TrainSummary {
        steps: state.step,
        checkpoint: last_ckpt.expect("a checkpoint exists"),
        last_val,
        seconds: t0.elapsed().as_secs_f64(),
        stopped_at_deadline: state.step < asked,
    })
}

/// Appends a step to the log (rank 0) and reports it.
fn record_step(
    log: &Path,
    root: bool,
    r: &StepReport,
    on_event: &mut dyn FnMut(Event),
) -> Result<()> {
    if root {
        append_line(log, &step_json(r))?;
    }
    on_event(Event::Step(r));
    Ok(())
}

/// The run directory's checkpoint folder (created by rank 0), step log and validation log.
fn run_files(out: &Path, root: bool) -> Result<[PathBuf; 3]> {
    let ckpt_dir = out.join("checkpoints");
    if root {
        std::fs::create_dir_all(&ckpt_dir)
            .map_err(|e| Error::at(&ckpt_dir, format!("cannot create run directory: {e}")))?;
    }
    Ok([ckpt_dir, out.join("log.jsonl"), out.join("val.jsonl")])
}

/// Writes what `--init` loaded to `init.json` and says it.
fn write_init_report(
    opts: &TrainOptions,
    r: &crate::nn::weights::InitReport,
    on_event: &mut dyn FnMut(Event),
) -> Result<()> {
    let text = serde_json::to_string_pretty(r).expect("the init report serialises");
    crate::data::io::write_atomic(&opts.out.join("init.json"), text.as_bytes())?;
    on_event(Event::Note(&init_note(r)));
    Ok(())
}

/// Steps of an epoch of `scenes · repeat` plan entries in batches of `batch` (the tail skipped); none is an error.
fn steps_per_epoch(scenes: usize, repeat: usize, batch: usize) -> Result<u64> {
    match (scenes * repeat / batch) as u64 {
        0 => Err(Error::msg(format!(
            "train.batch_size = {batch} is larger than an epoch ({scenes} scenes x repeat {repeat})"
        ))),
        n => Ok(n),
    }
}

/// The error of step `done` + 1, naming the last good checkpoint.
fn step_error(e: &Error, done: u64, last: Option<&Path>) -> Error {
    let kept = last.map_or("none yet".to_string(), |p| p.display().to_string());
    Error::msg(format!(
        "step {}: {e}; training stopped. Last good checkpoint: {kept}",
        done + 1
    ))
}

/// Scenes of each batch that one rank runs: B / ranks, refused unless the ranks divide B.
fn scenes_per_rank(batch: usize, comm: &dyn Collective) -> Result<usize> {
    let n = comm.size();
    if batch % n != 0 {
        return Err(Error::msg(format!(
            "train.batch_size = {batch} cannot be shared by {n} processes: the process count must divide the \
             batch size (for example --batch-size {})",
            n * batch.div_ceil(n)
        )));
    }
    Ok(batch / n)
}

/// Rank 0's deadline decides for every rank, so that they stop at the same step.
fn deadline_passed(opts: &TrainOptions, comm: &dyn Collective) -> bool {
    let Some(deadline) = opts.deadline else {
        return false; // no exchange per step for runs without a deadline
    };
    let passed = Instant::now() >= deadline;
    if comm.size() == 1 {
        return passed;
    }
    comm.all_gather(&[u8::from(passed)])[0] == [1]
}

/// The ranks' fingerprints of the config, the training data and the weights after `step` steps must agree
/// (checked at the start and every [`AGREE_EVERY`] steps; one process has nothing to check).
fn check_ranks_agree<T: Float>(
    comm: &dyn Collective,
    cfg: &Config,
    scenes: &[Arc<Scene>],
    store: &ParamStore<T>,
    step: u64,
) -> Result<()> {
    if comm.size() == 1 {
        return Ok(());
    }
    agree(
        comm,
        "config",
        &format!("{:016x}", fnv1a(cfg.to_toml().into_bytes())),
    )?;
    let data = scenes.iter().flat_map(|s| {
        let frames = s.frames.len() as u64;
        s.name.bytes().chain(frames.to_le_bytes())
    });
    agree(comm, "training data", &format!("{:016x}", fnv1a(data)))?;
    let weights = store.entries().iter().flat_map(|e| {
        e.value
            .data()
            .iter()
            .flat_map(|x| x.to_bits_u64().to_le_bytes())
    });
    agree(
        comm,
        &format!("weights after step {step}"),
        &format!("{:016x}", fnv1a(weights)),
    )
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
    root: bool,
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
            let (theirs, ours) = (ck.config.train.batch_size, opts.config.train.batch_size);
            if theirs != ours {
                return Err(Error::at(
                    path,
                    format!(
                        "the run trains {theirs} scene(s) per step and this command asks for {ours}: resume with \
                         --batch-size {theirs} (another batch is another training)"
                    ),
                ));
            }
            let opt = ck.optimizer(AdamWConfig::from_train(&ck.config.train), path)?;
            if root {
                truncate_log(log_path, ck.state.step)?;
                truncate_log(val_path, ck.state.step)?;
            }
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
            if root {
                for p in [log_path, val_path] {
                    let _ = std::fs::remove_file(p);
                }
            }
            (cfg, store, opt, state, init)
        }
    })
}

/// Validates on `val` after an epoch, shared by the ranks, and appends the result to `val.jsonl` (rank 0).
fn validate_and_log<T: Float>(
    det: &Detector,
    store: &ParamStore<T>,
    (val, comm): (&[Arc<Scene>], &dyn Collective),
    val_path: &Path,
    state: &RunState,
) -> Result<MapResult> {
    let r = validate_shared(det, store, val, comm)?;
    if comm.is_root() {
        append_line(
            val_path,
            &serde_json::json!({"step": state.step, "epoch": state.epoch, "mAP": r.map, "mAR": r.mar}),
        )?;
    }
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
    let mut v = serde_json::json!({
        "step": r.step, "epoch": r.epoch, "lr": r.lr, "grad_norm": r.grad_norm,
        "seconds": r.seconds, "losses": losses,
    });
    if let Some(t) = r.exchange {
        v["exchange_bytes"] = serde_json::json!(t.bytes);
        v["exchange_seconds"] = serde_json::json!(t.seconds);
    }
    v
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
