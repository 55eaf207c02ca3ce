//! The `go-n3rdet` command line.
#![allow(clippy::manual_is_multiple_of)]

use std::path::PathBuf;

use clap::{Parser, Subcommand, ValueEnum};
use go_n3rdet::data::{self, Layout};
use go_n3rdet::error::{Error, Result};

#[derive(Parser)]
#[command(
    name = "go-n3rdet",
    version,
    about = "GO-N3RDet multi-view indoor 3D object detection, pure Rust on the CPU"
)]
struct Cli {
    /// Worker threads, at least 1 (default: all cores).
    #[arg(long, global = true, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    threads: Option<usize>,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Clone, Copy, ValueEnum)]
enum LayoutArg {
    Scannet,
    Arkit,
}

impl From<LayoutArg> for Layout {
    fn from(l: LayoutArg) -> Self {
        match l {
            LayoutArg::Scannet => Layout::Scannet,
            LayoutArg::Arkit => Layout::Arkit,
        }
    }
}

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq)]
enum DtypeArg {
    F32,
    F64,
}

#[derive(Subcommand)]
enum Cmd {
    /// Print the thread count, the detected SIMD level and the build profile.
    Info,
    /// Print a preset's TOML (to copy and edit), or validate a config file and print it normalised.
    Config {
        /// Preset name (tiny, imvoxelnet-r50) or a TOML file.
        preset: String,
    },
    /// Generate synthetic furnished rooms with posed RGB-D views in the ScanNet or ARKitScenes layout.
    Synth {
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
        /// Number of scenes.
        #[arg(long, default_value_t = 4)]
        scenes: usize,
        /// Views per scene.
        #[arg(long, default_value_t = 30)]
        views: usize,
        /// Seed (the same seed gives byte-identical files).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Image size WxH.
        #[arg(long, default_value = "320x240")]
        size: String,
        /// On-disk layout.
        #[arg(long, value_enum, default_value = "scannet")]
        layout: LayoutArg,
        /// Comma-separated splits to fill; with several, the last gets ~20% of the scenes.
        #[arg(long, default_value = "train,val")]
        split: String,
    },
    /// Train a detector on the train split of a data root (resumable; see the run directory's files).
    Train {
        /// Preset name or TOML file.
        #[arg(long, default_value = "small")]
        config: String,
        /// Data root (ScanNet or ARKitScenes layout).
        #[arg(long)]
        data: PathBuf,
        /// Run directory (log, checkpoints, loss curve).
        #[arg(long)]
        out: PathBuf,
        /// Optimiser steps (default: the config's epochs).
        #[arg(long, conflicts_with = "epochs")]
        steps: Option<u64>,
        /// Epochs of `repeat` passes over the train split.
        #[arg(long)]
        epochs: Option<usize>,
        /// Seed of initialisation, scene order and view sampling.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Element type.
        #[arg(long, value_enum, default_value = "f32")]
        dtype: DtypeArg,
        /// Continue from the newest checkpoint in --out (bit-identical to an uninterrupted run).
        #[arg(long)]
        resume: bool,
        /// Also checkpoint every N steps.
        #[arg(long, default_value_t = 0)]
        checkpoint_every: u64,
        /// Skip validation at epoch ends.
        #[arg(long)]
        no_val: bool,
        /// ImageNet backbone weights (safetensors, torchvision names) to start from.
        #[arg(long)]
        backbone_weights: Option<PathBuf>,
        /// Layout (default: detected).
        #[arg(long, value_enum)]
        layout: Option<LayoutArg>,
        /// Train without frames whose images fail the check before step 1 (each dropped with a warning)
        /// instead of stopping.
        #[arg(long)]
        skip_bad_frames: bool,
    },
    /// Evaluate a checkpoint on a split: per-class AP and recall at IoU 0.25 and 0.5, mAP, mAR.
    Eval {
        /// Checkpoint (from `train`, `demo` or `import`).
        #[arg(long)]
        checkpoint: PathBuf,
        /// Data root.
        #[arg(long)]
        data: PathBuf,
        /// Split.
        #[arg(long, default_value = "val")]
        split: String,
        /// Also write the results as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Layout (default: detected).
        #[arg(long, value_enum)]
        layout: Option<LayoutArg>,
    },
    /// Detect objects in one scene: boxes as JSON, detections drawn on source views with a bird's-eye plot.
    Predict {
        /// Checkpoint.
        #[arg(long)]
        checkpoint: PathBuf,
        /// Data root holding the scene.
        #[arg(long)]
        data: PathBuf,
        /// Scene id.
        #[arg(long)]
        scene: String,
        /// Output folder (predictions.json, detections.png).
        #[arg(long)]
        out: PathBuf,
        /// Minimum score of the boxes drawn (all are written to JSON).
        #[arg(long, default_value_t = 0.3)]
        min_score: f64,
        /// Layout (default: detected).
        #[arg(long, value_enum)]
        layout: Option<LayoutArg>,
    },
    /// Render a novel view of a scene with the NeRF branch beside its ground truth (RGB and depth).
    Render {
        /// Checkpoint of a model with a NeRF branch.
        #[arg(long)]
        checkpoint: PathBuf,
        /// Data root holding the scene.
        #[arg(long)]
        data: PathBuf,
        /// Scene id.
        #[arg(long)]
        scene: String,
        /// Output PNG.
        #[arg(long)]
        out: PathBuf,
        /// Seed of the view choice (which frame is the target).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Layout (default: detected).
        #[arg(long, value_enum)]
        layout: Option<LayoutArg>,
    },
    /// Write a checkpoint's parameters and buffers under mmdet3d / NeRF-Det names (safetensors).
    Export {
        /// Checkpoint.
        #[arg(long)]
        checkpoint: PathBuf,
        /// Output weights file.
        #[arg(long)]
        out: PathBuf,
        /// Element type written.
        #[arg(long, value_enum, default_value = "f32")]
        dtype: DtypeArg,
    },
    /// Build a checkpoint from a weights file with mmdet3d / NeRF-Det names and a config.
    Import {
        /// Preset or TOML file describing the model.
        #[arg(long)]
        config: String,
        /// Weights (safetensors, reference names).
        #[arg(long)]
        weights: PathBuf,
        /// Output checkpoint.
        #[arg(long)]
        out: PathBuf,
    },
    /// Dump named inputs, parameters, activations, losses and gradients of one training pass on a generated
    /// scene (safetensors), for comparing another backend layer by layer.
    Trace {
        /// Preset or TOML file.
        #[arg(long, default_value = "tiny")]
        config: String,
        /// Seed of the scene, the view choice and the initialisation.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output file.
        #[arg(long)]
        out: PathBuf,
        /// Element type.
        #[arg(long, value_enum, default_value = "f32")]
        dtype: DtypeArg,
    },
    /// Compare two traces tensor by tensor (A against the reference B), in data-flow order: max abs / rel error,
    /// share outside tolerance, ULP distance, the first divergence, and tensors missing on either side. Exits 1
    /// when a tensor exceeds the tolerance or shapes differ.
    Compare {
        /// The trace under test.
        a: PathBuf,
        /// The reference trace.
        b: PathBuf,
        /// Relative tolerance: |a − b| ≤ atol + rtol·|b|.
        #[arg(long, default_value_t = 1e-5)]
        rtol: f64,
        /// Absolute tolerance.
        #[arg(long, default_value_t = 1e-8)]
        atol: f64,
        /// Also write the comparison as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Everything on defaults: synthetic rooms -> training of `small` from scratch -> held-out mAP -> pictures.
    Demo {
        /// Output folder.
        #[arg(long, default_value = "demo-out")]
        out: PathBuf,
        /// Time budget in minutes.
        #[arg(long, default_value_t = 15.0)]
        minutes: f64,
        /// Preset or TOML file.
        #[arg(long, default_value = "small")]
        config: String,
        /// Rooms to generate (20% held out).
        #[arg(long, default_value_t = 30)]
        scenes: usize,
        /// Views per room.
        #[arg(long, default_value_t = 40)]
        views: usize,
        /// Seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Train exactly this many steps instead of filling the time budget.
        #[arg(long)]
        steps: Option<u64>,
    },
    /// The paper's ablations (Tables 3-5) on generated rooms: rows x seeds trained for equal steps, evaluated on
    /// a held-out split; writes OUT/table.md, table.json and ablation.png. Resumes when run again.
    Ablate {
        /// Output folder (data, one run folder per row and seed, the table).
        #[arg(long)]
        out: PathBuf,
        /// Comma-separated rows; the first is the reference for the deltas. Rows: naive, peom, nerf-det, dis, oom,
        /// peom-nerf, peom-dis, full, full-no-opacity, full-no-depth, full-detach, nerf-det-detach, peom-mean-pool,
        /// nerf-det-no-pe, nerf-det-no-opacity, full-no-pe, peom-no-encoder, peom-relative, peom-zero-offsets,
        /// full-relative, t5-uniform, t5-uniform-2x, t5-importance, t5-importance-2x, t5-union.
        #[arg(long, default_value = "naive,nerf-det,peom-dis,full")]
        rows: String,
        /// Seeds per row (0..N): initialisation, scene order, views, origin shifts.
        #[arg(long, default_value_t = 3)]
        seeds: usize,
        /// Training steps of every run.
        #[arg(long, default_value_t = 700)]
        steps: u64,
        /// Rooms to generate (20% held out).
        #[arg(long, default_value_t = 60)]
        scenes: usize,
        /// Views per room.
        #[arg(long, default_value_t = 40)]
        views: usize,
        /// Preset or TOML file every row starts from.
        #[arg(long, default_value = "small")]
        base: String,
        /// Seed of the generated rooms.
        #[arg(long, default_value_t = 0)]
        data_seed: u64,
    },
    /// Validate a data set before training: every scene of every split, every image fully decoded, poses,
    /// intrinsics, boxes, classes, frame counts and split lists. Exits 1 on errors (warnings alone exit 0).
    Check {
        /// Data root (ScanNet or ARKitScenes layout).
        #[arg(long)]
        data: PathBuf,
        /// Layout (default: detected).
        #[arg(long, value_enum)]
        layout: Option<LayoutArg>,
        /// Splits to check, comma-separated (default: every split that exists).
        #[arg(long, value_delimiter = ',')]
        split: Vec<String>,
        /// Also write the findings as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Draw a contact sheet of a scene's views with its GT boxes and a bird's-eye plot.
    ShowScene {
        /// Data root (ScanNet or ARKitScenes layout; detected from its contents).
        #[arg(long)]
        data: PathBuf,
        /// Scene id.
        #[arg(long)]
        scene: String,
        /// Output PNG.
        #[arg(long)]
        out: PathBuf,
        /// Number of views on the sheet.
        #[arg(long, default_value_t = 6)]
        views: usize,
        /// Layout (default: ScanNet if DATA/posed_images exists, else ARKitScenes).
        #[arg(long, value_enum)]
        layout: Option<LayoutArg>,
    },
}

fn parse_size(s: &str) -> Result<(usize, usize)> {
    let bad = || Error::msg(format!("--size '{s}' must look like 320x240"));
    let (w, h) = s.split_once(['x', 'X']).ok_or_else(bad)?;
    Ok((
        w.trim().parse().map_err(|_| bad())?,
        h.trim().parse().map_err(|_| bad())?,
    ))
}

/// A hidden-when-no-terminal progress bar with `template` (indicatif syntax).
fn progress_bar(template: &str) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(0);
    bar.set_style(indicatif::ProgressStyle::with_template(template).expect("template"));
    bar
}

/// A line above the progress bar, or on stderr when there is no terminal (the bar is hidden then).
fn note(bar: &indicatif::ProgressBar, line: String) {
    if bar.is_hidden() {
        eprintln!("{line}");
    } else {
        bar.println(line);
    }
}

/// The layout asked for, or the one detected from the data root's contents.
fn layout_of(arg: Option<LayoutArg>, root: &std::path::Path) -> Layout {
    arg.map(Layout::from)
        .unwrap_or_else(|| data::detect_layout(root))
}

/// A checkpoint and the model its config describes.
fn load_model(
    path: &std::path::Path,
) -> Result<(
    go_n3rdet::train::checkpoint::Checkpoint<f32>,
    go_n3rdet::model::detector::Detector,
)> {
    let ck = go_n3rdet::train::checkpoint::load::<f32>(path)?;
    let (det, _) = go_n3rdet::model::detector::Detector::new::<f32>(&ck.config, 0);
    Ok((ck, det))
}

fn run_train<T: go_n3rdet::Float>(opts: &go_n3rdet::train::trainer::TrainOptions) -> Result<()> {
    use go_n3rdet::train::trainer::{Event, train};
    let bar = progress_bar("{bar:30} {pos}/{len} steps  {elapsed} (eta {eta})  {msg}");
    let mut rate = 0.0f64;
    let summary = train::<T>(opts, &mut |ev| match ev {
        Event::Start(done, total) => {
            bar.set_length(total);
            bar.set_position(done);
            if done > 0 {
                note(&bar, format!("resuming at step {done}"));
            }
        }
        Event::Step(r) => {
            rate = if rate == 0.0 {
                1.0 / r.seconds
            } else {
                0.9 * rate + 0.1 / r.seconds
            };
            let terms: Vec<String> = r
                .losses
                .iter()
                .map(|(n, v)| format!("{}={v:.3}", n.trim_end_matches("_loss")))
                .collect();
            bar.set_position(r.step);
            if bar.is_hidden() && (r.step % 25 == 0 || r.step == r.total) {
                eprintln!(
                    "step {}/{} epoch {} lr {:.2e} {} |g| {:.2}",
                    r.step,
                    r.total,
                    r.epoch,
                    r.lr,
                    r.losses
                        .iter()
                        .map(|(n, v)| format!("{n} {v:.4}"))
                        .collect::<Vec<_>>()
                        .join(" "),
                    r.grad_norm
                );
            }
            bar.set_message(format!(
                "ep {} lr {:.1e} {} |g| {:.2} {:.2} steps/s",
                r.epoch,
                r.lr,
                terms.join(" "),
                r.grad_norm,
                rate
            ));
        }
        Event::Validation(epoch, m) => note(
            &bar,
            format!(
                "epoch {epoch}: val mAP@0.25 {:.4}  mAP@0.5 {:.4}",
                m.map[0], m.map[1]
            ),
        ),
        Event::Checkpoint(_) => {}
        Event::Warning(w) => note(&bar, format!("warning: {w}")),
    })?;
    bar.finish_and_clear();
    println!(
        "trained {} steps in {:.0} s; checkpoint {}; log {}; loss curve {}",
        summary.steps,
        summary.seconds,
        summary.checkpoint.display(),
        opts.out.join("log.jsonl").display(),
        opts.out.join("loss.png").display()
    );
    Ok(())
}

/// `ablate`: one progress bar per run, a line per finished run, the table at the end.
fn cmd_ablate(opts: go_n3rdet::ablate::AblateOptions) -> Result<()> {
    use go_n3rdet::ablate::{AblateEvent, run};
    use go_n3rdet::train::trainer::Event;
    let bar = progress_bar("{prefix} {bar:30} {pos}/{len} steps  {elapsed} (eta {eta})");
    let t = std::time::Instant::now();
    run(&opts, &mut |e| match e {
        AblateEvent::Phase(p) => note(&bar, format!("[{:>5.0} s] {p}", t.elapsed().as_secs_f64())),
        AblateEvent::Plan {
            todo,
            total,
            seconds,
        } => note(
            &bar,
            format!(
                "{todo} of {total} runs to do, estimated {:.0} min on this machine",
                seconds / 60.0
            ),
        ),
        AblateEvent::Run {
            row,
            seed,
            index,
            total,
        } => {
            bar.reset();
            bar.set_prefix(format!("run {}/{total} {row} seed {seed}", index + 1));
            note(
                &bar,
                format!(
                    "[{:>5.0} s] run {}/{total}: {row}, seed {seed}",
                    t.elapsed().as_secs_f64(),
                    index + 1
                ),
            );
        }
        AblateEvent::Train(Event::Start(done, total)) => {
            bar.set_length(total);
            bar.set_position(done);
        }
        AblateEvent::Train(Event::Step(r)) => {
            bar.set_position(r.step);
            if bar.is_hidden() && r.step % 100 == 0 {
                eprintln!("  step {}/{}", r.step, r.total);
            }
        }
        AblateEvent::Train(Event::Warning(w)) => note(&bar, format!("warning: {w}")),
        AblateEvent::Train(_) => {}
        AblateEvent::Done(r) => note(
            &bar,
            format!(
                "  {} seed {}: mAP@0.25 {:.4}, mAP@0.5 {:.4}, {:.2} s/step",
                r.row, r.seed, r.map[0], r.map[1], r.seconds_per_step
            ),
        ),
    })?;
    bar.finish_and_clear();
    print!(
        "{}",
        std::fs::read_to_string(opts.out.join("table.md")).unwrap_or_default()
    );
    println!("wrote {}", opts.out.join("table.md").display());
    Ok(())
}

fn run(cli: Cli) -> Result<()> {
    match cli.cmd {
        Cmd::Info => {
            println!("go-n3rdet {}", env!("CARGO_PKG_VERSION"));
            println!("threads: {}", rayon::current_num_threads());
            println!("simd: {}", go_n3rdet::sysinfo::simd_level());
            println!("profile: {}", go_n3rdet::sysinfo::build_profile());
        }
        Cmd::Config { preset } => match go_n3rdet::config::Config::preset_text(&preset) {
            Some(text) => print!("{text}"),
            None => print!("{}", go_n3rdet::config::Config::load(&preset)?.to_toml()),
        },
        Cmd::Synth {
            out,
            scenes,
            views,
            seed,
            size,
            layout,
            split,
        } => {
            let (width, height) = parse_size(&size)?;
            let splits: Vec<String> = split
                .split(',')
                .map(|s| s.trim().to_string())
                .filter(|s| !s.is_empty())
                .collect();
            let opts = data::synth::SynthOptions {
                scenes,
                views,
                seed,
                width,
                height,
                layout: layout.into(),
                splits,
            };
            let bar = progress_bar("synth {bar:30} {pos}/{len} scenes  {elapsed} (eta {eta})");
            bar.set_length(scenes as u64);
            let t = std::time::Instant::now();
            let made =
                data::synth::generate(&out, &opts, &|done, _| bar.set_position(done as u64))?;
            bar.finish_and_clear();
            let mpix = (scenes * views * width * height) as f64 / 1e6;
            println!(
                "wrote {} scenes x {views} views ({width}x{height}) to {} in {:.1} s ({:.1} Mpixel/s)",
                made.len(),
                out.display(),
                t.elapsed().as_secs_f64(),
                mpix / t.elapsed().as_secs_f64()
            );
            for sp in &opts.splits {
                let names: Vec<&str> = made
                    .iter()
                    .filter(|s| &s.split == sp)
                    .map(|s| s.name.as_str())
                    .collect();
                println!("  {sp}: {}", names.join(" "));
            }
        }
        Cmd::Compare {
            a,
            b,
            rtol,
            atol,
            json,
        } => cmd_compare(&a, &b, rtol, atol, json.as_deref())?,
        Cmd::Check {
            data: root,
            layout,
            split,
            json,
        } => {
            let layout = layout_of(layout, &root);
            cmd_check(&root, layout, &split, json.as_deref())?;
        }
        Cmd::Train {
            config,
            data: root,
            out,
            steps,
            epochs,
            seed,
            dtype,
            resume,
            checkpoint_every,
            no_val,
            backbone_weights,
            layout,
            skip_bad_frames,
        } => {
            use go_n3rdet::train::trainer::{Length, TrainOptions};
            let layout = layout_of(layout, &root);
            let opts = TrainOptions {
                config: go_n3rdet::config::Config::load(&config)?,
                data: root,
                layout,
                out,
                length: match (steps, epochs) {
                    (Some(n), _) => Length::Steps(n),
                    (None, Some(e)) => Length::Epochs(e),
                    _ => Length::Config,
                },
                seed,
                resume,
                checkpoint_every,
                validate: !no_val,
                backbone_weights,
                stop_after: None,
                deadline: None,
                skip_bad_frames,
            };
            match dtype {
                DtypeArg::F32 => run_train::<f32>(&opts)?,
                DtypeArg::F64 => run_train::<f64>(&opts)?,
            }
        }
        Cmd::Eval {
            checkpoint,
            data: root,
            split,
            json,
            layout,
        } => {
            use go_n3rdet::eval::detect::{format_table, predict_scenes, score, to_json};
            let layout = layout_of(layout, &root);
            let (ck, det) = load_model(&checkpoint)?;
            let scenes = go_n3rdet::train::trainer::load_split(&root, &split, layout)?;
            let bar = progress_bar("eval {bar:30} {pos}/{len} scenes  {elapsed}");
            bar.set_length(scenes.len() as u64);
            let preds = predict_scenes(&det, &ck.store, &scenes, &mut |d, _| {
                bar.set_position(d as u64)
            })?;
            bar.finish_and_clear();
            let r = score(&preds, &scenes);
            let classes = scenes[0].classes.clone();
            print!("{}", format_table(&r, &classes));
            let views = go_n3rdet::eval::detect::render_scenes(&det, &ck.store, &scenes)?;
            let nvs = go_n3rdet::eval::detect::render_scores(&views);
            if let Some((psnr, rmse)) = nvs {
                println!(
                    "novel views ({} scenes): PSNR {psnr:.2} dB, depth RMSE {rmse:.3} m",
                    views.len()
                );
            }
            if let Some(j) = json {
                let mut v = to_json(&r, &classes);
                if let Some((psnr, rmse)) = nvs {
                    v["novel_view_psnr"] = serde_json::json!(psnr);
                    v["novel_view_depth_rmse"] = serde_json::json!(rmse);
                }
                let text = serde_json::to_string_pretty(&v).expect("json");
                data::io::write_atomic(&j, text.as_bytes())?;
                println!("wrote {}", j.display());
            }
        }
        Cmd::Predict {
            checkpoint,
            data: root,
            scene,
            out,
            min_score,
            layout,
        } => {
            let layout = layout_of(layout, &root);
            let (ck, det) = load_model(&checkpoint)?;
            let s = std::sync::Arc::new(data::read_scene(&root, &scene, layout)?);
            for w in &s.warnings {
                eprintln!("warning: {w}");
            }
            let preds = go_n3rdet::eval::detect::predict_scenes(
                &det,
                &ck.store,
                std::slice::from_ref(&s),
                &mut |_, _| {},
            )?;
            let p = &preds[0];
            std::fs::create_dir_all(&out)
                .map_err(|e| Error::at(&out, format!("cannot create: {e}")))?;
            let json: Vec<serde_json::Value> = p
                .detections
                .iter()
                .map(|d| {
                    serde_json::json!({"center": d.center, "size": d.size, "score": d.score,
                        "label": d.label, "class": s.classes.get(d.label)})
                })
                .collect();
            let jp = out.join("predictions.json");
            data::io::write_atomic(
                &jp,
                serde_json::to_string_pretty(
                    &serde_json::json!({"scene": s.name, "detections": json}),
                )
                .expect("json")
                .as_bytes(),
            )?;
            let frames: Vec<usize> = (0..6.min(s.frames.len()))
                .map(|i| i * s.frames.len() / 6.min(s.frames.len()))
                .collect();
            let cv =
                go_n3rdet::viz::preview::detection_sheet(&s, &frames, &p.detections, min_score)?;
            let pp = out.join("detections.png");
            cv.save_png(&pp)?;
            println!(
                "{} detections ({} with score >= {min_score}); wrote {} and {}",
                p.detections.len(),
                p.detections.iter().filter(|d| d.score >= min_score).count(),
                jp.display(),
                pp.display()
            );
        }
        Cmd::Render {
            checkpoint,
            data: root,
            scene,
            out,
            seed,
            layout,
        } => {
            let layout = layout_of(layout, &root);
            let (ck, det) = load_model(&checkpoint)?;
            if det.nerf.is_none() {
                return Err(Error::at(
                    &checkpoint,
                    format!(
                        "config '{}' has no NeRF branch, so nothing can be rendered",
                        ck.config.name
                    ),
                ));
            }
            let s = data::read_scene(&root, &scene, layout)?;
            let pc = go_n3rdet::eval::detect::render_pipeline(&ck.config);
            let batch = data::pipeline::prepare(&s, &pc, seed, false)?;
            let v = det
                .render_target(&ck.store, &batch, 0)
                .ok_or_else(|| Error::msg(format!("scene {scene}: no target view")))?;
            let frame = &s.frames[batch.targets[0].frame].name;
            go_n3rdet::viz::render_sheet(&v, &format!("{scene} frame {frame}")).save_png(&out)?;
            println!(
                "rendered frame {frame} of {scene}: PSNR {:.2} dB, depth RMSE {:.3} m; wrote {}",
                v.psnr,
                v.depth_rmse,
                out.display()
            );
        }
        Cmd::Export {
            checkpoint,
            out,
            dtype,
        } => {
            let ck = go_n3rdet::train::checkpoint::load::<f64>(&checkpoint)?;
            let fd = match dtype {
                DtypeArg::F32 => go_n3rdet::nn::weights::FileDtype::F32,
                DtypeArg::F64 => go_n3rdet::nn::weights::FileDtype::F64,
            };
            let n = go_n3rdet::interchange::export_weights(&ck.store, &ck.config, &out, fd)?;
            println!("wrote {n} tensors to {}", out.display());
        }
        Cmd::Import {
            config,
            weights,
            out,
        } => {
            let cfg = go_n3rdet::config::Config::load(&config)?;
            let store = go_n3rdet::interchange::import_weights::<f32>(&cfg, &weights)?;
            let opt = go_n3rdet::train::optim::AdamW::new(
                go_n3rdet::train::optim::AdamWConfig::from_train(&cfg.train),
                &store,
            );
            let state = go_n3rdet::train::checkpoint::RunState {
                step: 0,
                epoch: 0,
                seed: 0,
                data_rng: go_n3rdet::SeededRng::new(0).state(),
            };
            go_n3rdet::train::checkpoint::save(&out, &cfg, &store, &opt, &state)?;
            println!(
                "imported {} tensors into {} (usable by eval, predict and export)",
                store.entries().len(),
                out.display()
            );
        }
        Cmd::Trace {
            config,
            seed,
            out,
            dtype,
        } => {
            let cfg = go_n3rdet::config::Config::load(&config)?;
            let n = match dtype {
                DtypeArg::F32 => go_n3rdet::interchange::write_trace::<f32>(&cfg, seed, &out)?,
                DtypeArg::F64 => go_n3rdet::interchange::write_trace::<f64>(&cfg, seed, &out)?,
            };
            println!("wrote {n} tensors to {}", out.display());
        }
        Cmd::Demo {
            out,
            minutes,
            config,
            scenes,
            views,
            seed,
            steps,
        } => {
            use go_n3rdet::demo::{DemoEvent, DemoOptions, run as run_demo};
            use go_n3rdet::train::trainer::Event;
            let opts = DemoOptions {
                out,
                minutes,
                config,
                scenes,
                views,
                seed,
                steps,
            };
            let bar =
                progress_bar("train {bar:30} {pos}/{len} steps  {elapsed} (eta {eta})  {msg}");
            let t = std::time::Instant::now();
            let s = run_demo(&opts, &mut |e| match e {
                DemoEvent::Phase(p) => {
                    note(&bar, format!("[{:>4.0} s] {p}", t.elapsed().as_secs_f64()))
                }
                DemoEvent::Train(Event::Start(_, total)) => bar.set_length(total),
                DemoEvent::Train(Event::Step(r)) => {
                    bar.set_position(r.step);
                    if bar.is_hidden() && r.step % 50 == 0 {
                        eprintln!("  step {}/{}", r.step, r.total);
                    }
                    let terms: Vec<String> = r
                        .losses
                        .iter()
                        .map(|(n, v)| format!("{}={v:.3}", n.trim_end_matches("_loss")))
                        .collect();
                    bar.set_message(format!(
                        "ep {} lr {:.0e} {}",
                        r.epoch,
                        r.lr,
                        terms.join(" ")
                    ));
                }
                DemoEvent::Train(Event::Warning(w)) => note(&bar, format!("warning: {w}")),
                DemoEvent::Train(_) => {}
            })?;
            bar.finish_and_clear();
            print!(
                "{}",
                std::fs::read_to_string(opts.out.join("metrics.txt")).unwrap_or_default()
            );
            println!(
                "demo done in {:.1} min: {} steps, held-out mAP@0.25 {:.4}, mAP@0.5 {:.4}\nreport: {}",
                s.seconds / 60.0,
                s.steps,
                s.map[0],
                s.map[1],
                s.report.display()
            );
        }
        Cmd::Ablate {
            out,
            rows,
            seeds,
            steps,
            scenes,
            views,
            base,
            data_seed,
        } => cmd_ablate(go_n3rdet::ablate::AblateOptions {
            out,
            rows: rows.split(',').map(|r| r.trim().to_string()).collect(),
            seeds,
            steps,
            scenes,
            views,
            base,
            data_seed,
        })?,
        Cmd::ShowScene {
            data: root,
            scene,
            out,
            views,
            layout,
        } => {
            let layout = layout_of(layout, &root);
            let s = data::read_scene(&root, &scene, layout)?;
            for w in &s.warnings {
                eprintln!("warning: {w}");
            }
            let cv = go_n3rdet::viz::preview::scene_preview(&s, views)?;
            cv.save_png(&out)?;
            println!(
                "wrote {} ({} frames, {} boxes)",
                out.display(),
                s.frames.len(),
                s.boxes.len()
            );
        }
    }
    Ok(())
}

/// `go-n3rdet compare`: one line per shared tensor, the first divergence, the missing names; exit 1 beyond
/// tolerance.
fn cmd_compare(
    a: &std::path::Path,
    b: &std::path::Path,
    rtol: f64,
    atol: f64,
    json: Option<&std::path::Path>,
) -> Result<()> {
    let c = go_n3rdet::interchange::compare_traces(a, b, rtol, atol)?;
    println!(
        "A = {} ({}), B = {} ({}); outside means |a - b| > {atol:e} + {rtol:e}·|b|",
        a.display(),
        c.dtypes.0,
        b.display(),
        c.dtypes.1
    );
    println!(
        "{:<48} {:>18} {:>10} {:>10} {:>9} {:>10}",
        "tensor", "shape", "max abs", "max rel", "outside", "max ULP"
    );
    for t in &c.tensors {
        let shape = if t.shape_a == t.shape_b {
            format!("{:?}", t.shape_a)
        } else {
            format!("{:?} vs {:?}", t.shape_a, t.shape_b)
        };
        let ulp = t.max_ulp.map_or("-".to_string(), |u| u.to_string());
        println!(
            "{:<48} {:>18} {:>10.3e} {:>10.3e} {:>8.3}% {:>10}{}",
            t.name,
            shape,
            t.max_abs,
            t.max_rel,
            100.0 * t.outside,
            ulp,
            if t.exceeds { "  EXCEEDS" } else { "" }
        );
    }
    for (side, names) in [("A", &c.only_in_a), ("B", &c.only_in_b)] {
        if !names.is_empty() {
            println!("only in {side} ({}): {}", names.len(), names.join(", "));
        }
    }
    if let Some(p) = json {
        let text = serde_json::to_string_pretty(&c).map_err(|e| Error::msg(e.to_string()))?;
        data::io::write_atomic(p, text.as_bytes())?;
    }
    let n_bad = c.tensors.iter().filter(|t| t.exceeds).count();
    match &c.first_divergence {
        Some(first) => Err(Error::msg(format!(
            "{n_bad} of {} tensors exceed the tolerance; the first in data-flow order is {first}",
            c.tensors.len()
        ))),
        None => {
            println!("all {} shared tensors within tolerance", c.tensors.len());
            Ok(())
        }
    }
}

/// `go-n3rdet check`: the per-scene summary, every finding with its file, and exit 1 on errors.
fn cmd_check(
    root: &std::path::Path,
    layout: Layout,
    splits: &[String],
    json: Option<&std::path::Path>,
) -> Result<()> {
    use go_n3rdet::data::check::{Severity, check_dataset};
    let bar = progress_bar("{bar:30} {pos}/{len} scenes  {elapsed} (eta {eta})");
    let report = check_dataset(root, layout, splits, true, &|done, total| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    })?;
    bar.finish_and_clear();
    for f in &report.split_findings {
        println!("{f}");
    }
    for s in &report.scenes {
        let (e, w) = (s.count(Severity::Error), s.count(Severity::Warning));
        let status = match (e, w) {
            (0, 0) => "ok".to_string(),
            _ => format!("{e} error(s), {w} warning(s)"),
        };
        println!(
            "{} ({}): {} frames, {} boxes: {status}",
            s.scene,
            s.splits.join(", "),
            s.frames,
            s.boxes
        );
        for f in &s.findings {
            println!("  {f}");
        }
    }
    if let Some(p) = json {
        let text = serde_json::to_string_pretty(&report).map_err(|e| Error::msg(e.to_string()))?;
        data::io::write_atomic(p, text.as_bytes())?;
    }
    let (e, w) = (
        report.count(Severity::Error),
        report.count(Severity::Warning),
    );
    println!(
        "checked {} scenes of {} in {}: {e} error(s), {w} warning(s)",
        report.scenes.len(),
        report.splits.join(", "),
        root.display()
    );
    if e > 0 {
        return Err(Error::msg(format!(
            "{e} error(s) in the data set {}",
            root.display()
        )));
    }
    Ok(())
}

fn main() {
    let cli = Cli::parse();
    if let Some(t) = cli.threads
        && let Err(e) = rayon::ThreadPoolBuilder::new()
            .num_threads(t)
            .build_global()
    {
        eprintln!("error: could not start {t} threads: {e}");
        std::process::exit(2);
    }
    if let Err(e) = run(cli) {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
