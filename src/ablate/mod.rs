//! `go-n3rdet ablate`: the paper's ablations (Tables 3–5) measured on held-out synthetic rooms. One data set is
//! generated, every row (a `--base` preset with the row's switches) is trained for exactly `--steps` steps with
//! each seed, every run is evaluated on the held-out split, and the table (mean ± std over seeds, the per-seed
//! values, NeRF PSNR, seconds per step, the delta to the first row) and a bar chart are written. Interrupted, it
//! resumes: finished runs are read back, an unfinished one continues from its newest checkpoint.
//!
//! Layout of `--out`: `ablate.json` (the options, checked on resume), `data/` (the rooms), `runs/<row>/seed<k>/`
//! (a `train` run directory plus `result.json` once evaluated), `table.md`, `table.json`, `ablation.png`.
//! Rows and their meaning: `docs/decisions.md`, "Ablation rows".
//!
//! One idea a file: `options` (what to run), `rows` (the predefined rows), `table` (what is reported); this file
//! runs them: the data, the pretraining, the plan and the loop over runs with its resume rules.

mod options;
mod rows;
mod table;

pub use options::{AblateOptions, pretrain_data_seed};
pub use rows::{DEPTH_FLOOR, GATE_BIAS, GATE_WARMUP, ROWS, Row, row_config};
pub use table::{RowSummary, RunResult, bar_chart, mean_std, summarise};

use self::table::table_markdown;
use crate::config::{Config, Fusion};
use crate::data::synth::{SynthOptions, generate};
use crate::data::{Layout, Scene};
use crate::error::{Error, Result};
use crate::eval::detect::{predict_scenes, render_scenes, render_scores, score};
use crate::model::detector::Detector;
use crate::train::collective::{Collective, Single, barrier};
use crate::train::trainer::{Event, Length, TrainOptions, load_split, train};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Progress reported to the caller.
pub enum AblateEvent<'a> {
    /// A phase (data generation, speed measurement).
    Phase(&'a str),
    /// The plan: runs to do (of all), and the estimated seconds for them.
    Plan {
        /// Runs still to train or evaluate.
        todo: usize,
        /// All runs.
        total: usize,
        /// Estimated seconds.
        seconds: f64,
    },
    /// Run `index` (0-based, of `total`) of row `row` with seed `seed` starts.
    Run {
        /// Row.
        row: &'a str,
        /// Seed.
        seed: u64,
        /// Index among all runs.
        index: usize,
        /// All runs.
        total: usize,
    },
    /// A training event of the current run.
    Train(Event<'a>),
    /// A run is evaluated.
    Done(&'a RunResult),
}

fn read_json<D: for<'de> Deserialize<'de>>(path: &Path) -> Result<D> {
    let text =
        std::fs::read_to_string(path).map_err(|e| Error::at(path, format!("cannot read: {e}")))?;
    serde_json::from_str(&text).map_err(|e| Error::at(path, format!("not valid: {e}")))
}

fn write_json<S: Serialize>(path: &Path, v: &S) -> Result<()> {
    let text = serde_json::to_string_pretty(v).expect("serialises");
    crate::data::io::write_atomic(path, text.as_bytes())
}

/// Median of the per-step seconds in a run's `log.jsonl`.
fn median_step_seconds(run: &Path) -> Result<f64> {
    let path = run.join("log.jsonl");
    let text = std::fs::read_to_string(&path)
        .map_err(|e| Error::at(&path, format!("cannot read: {e}")))?;
    let mut s: Vec<f64> = text
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|v| v["seconds"].as_f64())
        .collect();
    if s.is_empty() {
        return Ok(f64::NAN);
    }
    s.sort_by(f64::total_cmp);
    Ok(s[s.len() / 2])
}

/// What a trained model's volume looks like on one scene: the PEOM offsets (mean |Δ|, median and 95th
/// percentile in feature pixels over the (view, voxel) pairs that contribute) and the NeRF voxel opacity
/// (mean α and the share of α below 0.05 over the voxels some view sees).
type VolumeStats = (Option<[f64; 3]>, Option<[f64; 2]>);

/// [`VolumeStats`] of a model on `scene` (test-time pipeline, no gradient); the opacity is the gate at training
/// step `step` ([`crate::model::nerf::NerfBranch::gate`]), α itself for `None`.
fn volume_stats(
    det: &Detector,
    store: &crate::nn::ParamStore<f32>,
    scene: &Arc<Scene>,
    step: Option<u64>,
) -> Result<VolumeStats> {
    let batch = crate::data::pipeline::prepare(
        scene,
        &crate::eval::detect::test_pipeline(&det.cfg),
        crate::eval::detect::test_seed(0),
        false,
    )?;
    let ctx = crate::nn::Ctx::new(store, false);
    crate::autograd::no_grad(|| {
        let feat = det.features(&ctx, &batch);
        let vol = det.volume(&ctx, &feat, &batch);
        let offsets = vol.offsets.as_ref().map(|off| {
            let d = off.to_f64_vec();
            let mut mags: Vec<f64> = (0..vol.valid.len())
                .filter(|&i| vol.valid[i])
                .map(|i| d[2 * i].hypot(d[2 * i + 1]))
                .collect();
            if mags.is_empty() {
                return [0.0; 3];
            }
            mags.sort_by(f64::total_cmp);
            let q = |p: f64| mags[((mags.len() - 1) as f64 * p).round() as usize];
            [
                mags.iter().sum::<f64>() / mags.len() as f64,
                q(0.5),
                q(0.95),
            ]
        });
        let opacity = det.nerf.as_ref().map(|nb| {
            let maps = nb.source_maps(&ctx, &feat, &batch);
            let alpha = nb.voxel_opacity(&ctx, &maps, &vol, &batch).opacity;
            let a = nb.gate(&alpha, step).to_f64_vec();
            let seen: Vec<f64> = (0..a.len())
                .filter(|&j| vol.count[j] > 0)
                .map(|j| a[j])
                .collect();
            let n = seen.len().max(1) as f64;
            [
                seen.iter().sum::<f64>() / n,
                seen.iter().filter(|&&x| x < 0.05).count() as f64 / n,
            ]
        });
        Ok((offsets, opacity))
    })
}

/// The gate at step 0 of a run (its seeded init, then `init` loaded by name) on `scene`: (mean, share < 0.05);
/// `None` when the volume is not gated.
fn gate_at_start(
    cfg: &Config,
    seed: u64,
    init: Option<&Path>,
    scene: &Arc<Scene>,
) -> Result<Option<[f64; 2]>> {
    // without opacity scaling nothing gates the volume
    if !cfg.nerf.as_ref().is_some_and(|n| n.opacity_scaling) {
        return Ok(None);
    }
    let (det, mut store) = Detector::new::<f32>(cfg, seed);
    if let Some(p) = init {
        crate::nn::weights::load_by_name(&mut store, p)?;
    }
    Ok(volume_stats(&det, &store, scene, Some(0))?.1)
}

/// Evaluates a trained run on the held-out rooms.
fn evaluate_run(
    ckpt: &Path,
    run: &Path,
    row: &str,
    seed: u64,
    steps: u64,
    val: &[Arc<Scene>],
) -> Result<RunResult> {
    let ck = crate::train::checkpoint::load::<f32>(ckpt)?;
    let (det, _) = Detector::new::<f32>(&ck.config, 0);
    let (offsets, opacity) = volume_stats(&det, &ck.store, &val[0], None)?;
    let preds = predict_scenes(&det, &ck.store, val, &mut |_, _| {})?;
    let r = score(&preds, val);
    let psnr = if det.nerf.is_some() {
        let views = render_scenes(&det, &ck.store, &val[..val.len().min(2)])?;
        render_scores(&views).map(|p| p.0)
    } else {
        None
    };
    Ok(RunResult {
        row: row.into(),
        seed,
        steps,
        map: [r.map[0], r.map[1]],
        mar: [r.mar[0], r.mar[1]],
        psnr,
        seconds_per_step: median_step_seconds(run)?,
        offsets,
        opacity,
        gate_step0: None,
    })
}

/// Generates `scenes` rooms of `seed` into `dir` once (train and val splits); a finished set is reused.
fn generate_once(dir: &Path, opts: &AblateOptions, base: &Config, seed: u64) -> Result<()> {
    let done = dir.join("meta_data").join("scannetv2_val.txt");
    if !done.is_file() {
        let _ = std::fs::remove_dir_all(dir);
        let [w, h] = base.data.image_size;
        let synth = SynthOptions {
            scenes: opts.scenes,
            views: opts.views,
            seed,
            width: w,
            height: h,
            layout: Layout::Scannet,
            splits: vec!["train".into(), "val".into()],
        };
        generate(dir, &synth, &|_, _| {})?;
    }
    Ok(())
}

/// The data set: generated once, reused on resume.
fn prepare_data(opts: &AblateOptions, base: &Config) -> Result<(PathBuf, usize, Vec<Arc<Scene>>)> {
    let data = opts.out.join("data");
    generate_once(&data, opts, base, opts.data_seed)?;
    let val = load_split(&data, "val", Layout::Scannet)?;
    let n_train = crate::data::split_scene_ids(&data, "train", Layout::Scannet)?.len();
    Ok((data, n_train, val))
}

/// Options of one `train` run of the ablation (no validation, a checkpoint every 50 steps, resumed when the
/// folder has one).
fn run_options(
    cfg: Config,
    data: &Path,
    dir: &Path,
    steps: u64,
    seed: u64,
    init: Option<PathBuf>,
) -> TrainOptions {
    TrainOptions {
        resume: !crate::train::checkpoint::list(&dir.join("checkpoints")).is_empty(),
        checkpoint_every: 50,
        init,
        ..TrainOptions::new(cfg, data, dir, Length::Steps(steps), seed)
    }
}

/// The pretrained starts (docs/decisions.md, "Protocols"): for each fusion the rows use, the detector without
/// the NeRF branch (`naive` for mean fusion, `peom` for PEOM) trained `pretrain_steps` steps from scratch,
/// seed 0, at the base's rates, on rooms of [`pretrain_data_seed`]. Returns (fusion, checkpoint) pairs; finished
/// pretrainings are reused.
pub(super) fn pretrain(
    opts: &AblateOptions,
    base: &Config,
    configs: &[Config],
    on_event: &mut dyn FnMut(AblateEvent),
) -> Result<Vec<(Fusion, PathBuf)>> {
    let seed = pretrain_data_seed(opts.data_seed);
    on_event(AblateEvent::Phase(&format!(
        "generating the pretraining rooms (data seed {seed})"
    )));
    let data = opts.out.join("pretrain-data");
    generate_once(&data, opts, base, seed)?;
    let n_train = crate::data::split_scene_ids(&data, "train", Layout::Scannet)?.len();
    let mut out = Vec::new();
    for (fusion, row) in [(Fusion::Mean, "naive"), (Fusion::Peom, "peom")] {
        if !configs.iter().any(|c| c.volume.fusion == fusion) {
            continue;
        }
        let dir = opts.out.join("pretrain").join(row);
        let done = dir.join("pretrained.json");
        if let Ok(p) = read_json::<PathBuf>(&done) {
            out.push((fusion, p));
            continue;
        }
        on_event(AblateEvent::Phase(&format!(
            "pretraining `{row}` for {} steps",
            opts.pretrain_steps
        )));
        let mut cfg = row_config(base, row)?;
        cfg.train.fit_repeat(opts.pretrain_steps, n_train);
        let topts = run_options(cfg, &data, &dir, opts.pretrain_steps, 0, None);
        let summary = train::<f32>(&topts, &mut |e| on_event(AblateEvent::Train(e)))?;
        write_json(&done, &summary.checkpoint)?;
        out.push((fusion, summary.checkpoint));
    }
    Ok(out)
}

/// Seconds the runs still to do will take: one measured step per row with runs left, times their steps, plus
/// the evaluation of `n_val` held-out rooms.
fn estimate_seconds(
    opts: &AblateOptions,
    configs: &[Config],
    runs: &[(usize, u64)],
    todo: &[bool],
    (data, n_val): (&Path, usize),
) -> Result<f64> {
    let mut est = 0.0;
    for (r, cfg) in configs.iter().enumerate() {
        let left = runs
            .iter()
            .zip(todo)
            .filter(|((rr, _), t)| *rr == r && **t)
            .count();
        if left > 0 {
            let sps = crate::demo::step_seconds(cfg, data)?;
            est += left as f64 * (opts.steps as f64 * sps * 1.1 + n_val as f64 * sps * 2.0);
        }
    }
    Ok(est)
}

/// Runs (or resumes) an ablation and writes its table and chart. Returns the rows' summaries.
pub fn run(opts: &AblateOptions, on_event: &mut dyn FnMut(AblateEvent)) -> Result<Vec<RowSummary>> {
    run_shared(opts, &Single, on_event)
}

/// Checks the options and, on rank 0, the folder: a resumed ablation must have been made with the same data
/// options. Writes `ablate.json`.
fn check_folder(opts: &AblateOptions, root: bool) -> Result<()> {
    if opts.rows.is_empty() || opts.seeds == 0 || opts.steps == 0 {
        return Err(Error::msg(
            "ablate: --rows, --seeds and --steps must not be empty or 0",
        ));
    }
    if opts.scenes < 3 {
        return Err(Error::msg(
            "ablate: --scenes must be at least 3 (train and held-out rooms)",
        ));
    }
    if !root {
        return Ok(());
    }
    std::fs::create_dir_all(&opts.out)
        .map_err(|e| Error::at(&opts.out, format!("cannot create output folder: {e}")))?;
    // resuming must not mix runs of other options
    let manifest = opts.out.join("ablate.json");
    if manifest.is_file() {
        let old: AblateOptions = read_json(&manifest)?;
        let same_data = old.scenes == opts.scenes
            && old.views == opts.views
            && old.data_seed == opts.data_seed
            && old.base == opts.base
            && old.steps == opts.steps
            && old.pretrain_steps == opts.pretrain_steps;
        if !same_data {
            return Err(Error::at(
                &manifest,
                "this folder holds an ablation with other --scenes, --views, --data-seed, --base, --steps or \
                 --pretrain-steps; choose a new --out",
            ));
        }
    }
    write_json(&manifest, opts)
}

/// [`run`] with the runs shared by the processes of `comm` (docs/distributed.md): rank 0 generates the rooms and
/// pretrains, then the runs still to do are dealt out in turn, each trained and evaluated by one rank in one
/// process (so a run's result does not depend on who ran it), and rank 0 writes the table from every run's
/// `result.json`.
pub fn run_shared(
    opts: &AblateOptions,
    comm: &dyn Collective,
    on_event: &mut dyn FnMut(AblateEvent),
) -> Result<Vec<RowSummary>> {
    let root = comm.is_root();
    check_folder(opts, root)?;
    let base = Config::load(&opts.base)?;
    let configs: Vec<Config> = opts
        .rows
        .iter()
        .map(|r| row_config(&base, r))
        .collect::<Result<_>>()?;
    on_event(AblateEvent::Phase("generating synthetic rooms"));
    // rank 0 first; the others then find the rooms and the pretrained starts made
    let mut prepared = None;
    for turn in [true, false] {
        if root == turn {
            let (data, n_train, val) = prepare_data(opts, &base)?;
            let starts = if opts.pretrain_steps > 0 {
                pretrain(opts, &base, &configs, on_event)?
            } else {
                Vec::new()
            };
            prepared = Some((data, n_train, val, starts));
        }
        barrier(comm);
    }
    let (data, n_train, val, starts) = prepared.expect("every rank prepared");

    let runs: Vec<(usize, u64)> = (0..configs.len())
        .flat_map(|r| (0..opts.seeds as u64).map(move |s| (r, s)))
        .collect();
    let dir_of = |r: usize, s: u64| {
        opts.out
            .join("runs")
            .join(&opts.rows[r])
            .join(format!("seed{s}"))
    };
    let todo: Vec<bool> = runs
        .iter()
        .map(|&(r, s)| !dir_of(r, s).join("result.json").is_file())
        .collect();
    if root {
        on_event(AblateEvent::Phase(
            "measuring the training speed of each row",
        ));
        let est = estimate_seconds(opts, &configs, &runs, &todo, (&data, val.len()))?;
        on_event(AblateEvent::Plan {
            todo: todo.iter().filter(|t| **t).count(),
            total: runs.len(),
            seconds: est / comm.size() as f64,
        });
    }
    barrier(comm);
    let to_do = (0..runs.len()).filter(|&i| todo[i]);
    for index in to_do.skip(comm.rank()).step_by(comm.size()) {
        let (r, seed) = runs[index];
        on_event(AblateEvent::Run {
            row: &opts.rows[r],
            seed,
            index,
            total: runs.len(),
        });
        let dir = dir_of(r, seed);
        let mut cfg = configs[r].clone();
        cfg.train.fit_repeat(opts.steps, n_train);
        // the pretrained protocol: the row's fusion's start, fine-tuned at the reference's rates
        let init = starts
            .iter()
            .find(|(f, _)| *f == cfg.volume.fusion)
            .map(|(_, p)| p.clone());
        if init.is_some() {
            cfg.use_finetune_protocol();
        }
        let gate0 = gate_at_start(&cfg, seed, init.as_deref(), &val[0])?;
        let topts = run_options(cfg, &data, &dir, opts.steps, seed, init);
        let summary = train::<f32>(&topts, &mut |e| on_event(AblateEvent::Train(e)))?;
        let mut res = evaluate_run(
            &summary.checkpoint,
            &dir,
            &opts.rows[r],
            seed,
            summary.steps,
            &val,
        )?;
        res.gate_step0 = gate0;
        write_json(&dir.join("result.json"), &res)?;
        on_event(AblateEvent::Done(&res));
    }
    barrier(comm);
    if !root {
        return Ok(Vec::new());
    }
    let results: Vec<RunResult> = runs
        .iter()
        .map(|&(r, s)| read_json(&dir_of(r, s).join("result.json")))
        .collect::<Result<_>>()?;
    let summaries = summarise(&opts.rows, &results);
    let gt: usize = val.iter().map(|s| s.boxes.len()).sum();
    let md = table_markdown(opts, &summaries, val.len(), gt);
    crate::data::io::write_atomic(&opts.out.join("table.md"), md.as_bytes())?;
    write_json(
        &opts.out.join("table.json"),
        &serde_json::json!({
            "options": opts, "held_out_rooms": val.len(), "held_out_boxes": gt,
            "rows": summaries, "runs": results,
        }),
    )?;
    bar_chart(&summaries).save_png(&opts.out.join("ablation.png"))?;
    Ok(summaries)
}
