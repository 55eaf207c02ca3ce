//! Training verbs: `train` (one run), `demo` (rooms -> training -> held-out mAP -> pictures) and `ablate` (the
//! paper's tables as rows x seeds).

use std::path::PathBuf;
use std::time::Instant;

use clap::Args;
use go_n3rdet::Float;
use go_n3rdet::ablate::{AblateEvent, AblateOptions};
use go_n3rdet::config::Config;
use go_n3rdet::demo::{DemoEvent, DemoOptions};
use go_n3rdet::error::Result;
use go_n3rdet::train::collective::Collective;
use go_n3rdet::train::trainer::{Event, Length, StepReport, TrainOptions, train_on};

use super::{
    DtypeArg, LayoutArg, layout_of, loss_terms, note, processes, progress_bar, run_shared,
};

/// Flags of `train`.
#[derive(Args)]
pub struct TrainArgs {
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
    /// A checkpoint (or weights under our names) to start from: every tensor it has is loaded by name, the rest
    /// (for example the NeRF branch after a detector-only pretraining) start from their seeded init.
    #[arg(long)]
    init: Option<PathBuf>,
    /// Train at the reference's fine-tuning rates over the pretrained start: AdamW lr 2e-4, weight decay 0.01,
    /// backbone x0.1, clip 35, stem and layer1 frozen, BN in eval mode.
    #[arg(long)]
    finetune: bool,
    /// Scenes per optimiser step, their gradients averaged in scene order (default: the config's
    /// train.batch_size). Under mpirun the ranks share each batch; their count must divide it.
    #[arg(long, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    batch_size: Option<usize>,
    /// Layout (default: detected).
    #[arg(long, value_enum)]
    layout: Option<LayoutArg>,
    /// Train without frames whose images fail the check before step 1 (each dropped with a warning)
    /// instead of stopping.
    #[arg(long)]
    skip_bad_frames: bool,
}

/// Flags of `demo`.
#[derive(Args)]
pub struct DemoArgs {
    /// Output folder.
    #[arg(long, default_value = "demo-out")]
    out: PathBuf,
    /// Time budget in minutes.
    #[arg(long, default_value_t = 15.0)]
    minutes: f64,
    /// Preset or TOML file.
    #[arg(long, default_value = "small")]
    config: String,
    /// Rooms to generate (20% held out: 8 of the default 40).
    #[arg(long, default_value_t = 40)]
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
}

/// Flags of `ablate`.
#[derive(Args)]
pub struct AblateArgs {
    /// Output folder (data, one run folder per row and seed, the table).
    #[arg(long)]
    out: PathBuf,
    /// Comma-separated rows; the first is the reference for the deltas. Rows: naive, peom, nerf-det, dis, oom,
    /// peom-nerf, peom-dis, full, full-no-opacity, full-no-depth, full-detach, nerf-det-detach, peom-mean-pool,
    /// nerf-det-no-pe, nerf-det-no-opacity, full-no-pe, peom-no-encoder, peom-relative, peom-zero-offsets,
    /// full-relative, t5-uniform, t5-uniform-2x, t5-importance, t5-importance-2x, t5-union; the NeRF couplings:
    /// nerf-det-detach-no-opacity (control), full-no-offset-grad, full-gate-warmup, full-gate-bias,
    /// full-softplus, full-stable, nerf-det-stable.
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
    /// Pretrain the detector without the NeRF branch for N steps on other rooms (a data seed derived from
    /// --data-seed), then fine-tune every row from it at the reference's rates (lr 2e-4, backbone x0.1, stem
    /// and layer1 frozen, BN in eval mode); 0 trains every row from scratch.
    #[arg(long, default_value_t = 0)]
    pretrain_steps: u64,
}

/// `go-n3rdet train`: a progress bar with the losses (a log line every 25 steps without a terminal), the
/// validation mAP at epoch ends, and the files written.
pub fn cmd_train(a: TrainArgs) -> Result<()> {
    let mut config = Config::load(&a.config)?;
    if a.finetune {
        config.use_finetune_protocol();
    }
    if let Some(b) = a.batch_size {
        config.train.batch_size = b;
    }
    let opts = TrainOptions {
        config,
        layout: layout_of(a.layout, &a.data),
        data: a.data,
        out: a.out,
        length: match (a.steps, a.epochs) {
            (Some(n), _) => Length::Steps(n),
            (None, Some(e)) => Length::Epochs(e),
            _ => Length::Config,
        },
        seed: a.seed,
        resume: a.resume,
        checkpoint_every: a.checkpoint_every,
        validate: !a.no_val,
        backbone_weights: a.backbone_weights,
        init: a.init,
        stop_after: None,
        deadline: None,
        skip_bad_frames: a.skip_bad_frames,
    };
    let comm = processes()?;
    run_shared(comm.as_ref(), || match a.dtype {
        DtypeArg::F32 => train_with::<f32>(&opts, comm.as_ref()),
        DtypeArg::F64 => train_with::<f64>(&opts, comm.as_ref()),
    })
}

/// The full log line of a step, printed when there is no terminal for the bar.
fn step_line(r: &StepReport) -> String {
    let losses: Vec<String> = r
        .losses
        .iter()
        .map(|(n, v)| format!("{n} {v:.4}"))
        .collect();
    format!(
        "step {}/{} epoch {} lr {:.2e} {} |g| {:.2}",
        r.step,
        r.total,
        r.epoch,
        r.lr,
        losses.join(" "),
        r.grad_norm
    )
}

fn train_with<T: Float>(opts: &TrainOptions, comm: &dyn Collective) -> Result<()> {
    if !comm.is_root() {
        // rank 0 reports for the run; the others say only what goes wrong
        train_on::<T>(opts, comm, &mut |_| {})?;
        return Ok(());
    }
    let bar = progress_bar("{bar:30} {pos}/{len} steps  {elapsed} (eta {eta})  {msg}");
    let mut rate = 0.0f64;
    let summary = train_on::<T>(opts, comm, &mut |ev| match ev {
        Event::Start(done, total) => {
            bar.set_length(total);
            bar.set_position(done);
            if done > 0 {
                note(&bar, format!("resuming at step {done}"));
            }
            if comm.size() > 1 {
                note(
                    &bar,
                    format!("{} processes share each batch (MPI)", comm.size()),
                );
            }
        }
        Event::Step(r) => {
            // steps per second, smoothed
            rate = if rate == 0.0 {
                1.0 / r.seconds
            } else {
                0.9 * rate + 0.1 / r.seconds
            };
            bar.set_position(r.step);
            if bar.is_hidden() && (r.step % 25 == 0 || r.step == r.total) {
                eprintln!("{}", step_line(r));
            }
            bar.set_message(format!(
                "ep {} lr {:.1e} {} |g| {:.2} {rate:.2} steps/s",
                r.epoch,
                r.lr,
                loss_terms(r),
                r.grad_norm,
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
        Event::Note(n) => note(&bar, n.to_string()),
    })?;
    bar.finish_and_clear();
    say!(
        "trained {} steps in {:.0} s; checkpoint {}; log {}; loss curve {}",
        summary.steps,
        summary.seconds,
        summary.checkpoint.display(),
        opts.out.join("log.jsonl").display(),
        opts.out.join("loss.png").display()
    );
    Ok(())
}

/// `go-n3rdet demo`: one line per phase, a training bar, then the metrics and the report's path.
pub fn cmd_demo(a: DemoArgs) -> Result<()> {
    let opts = DemoOptions {
        out: a.out,
        minutes: a.minutes,
        config: a.config,
        scenes: a.scenes,
        views: a.views,
        seed: a.seed,
        steps: a.steps,
    };
    let bar = progress_bar("train {bar:30} {pos}/{len} steps  {elapsed} (eta {eta})  {msg}");
    let t = Instant::now();
    let s = go_n3rdet::demo::run(&opts, &mut |e| match e {
        DemoEvent::Phase(p) => note(&bar, format!("[{:>4.0} s] {p}", t.elapsed().as_secs_f64())),
        DemoEvent::Train(Event::Start(_, total)) => bar.set_length(total),
        DemoEvent::Train(Event::Step(r)) => {
            bar.set_position(r.step);
            if bar.is_hidden() && r.step % 50 == 0 {
                eprintln!("  step {}/{}", r.step, r.total);
            }
            bar.set_message(format!("ep {} lr {:.0e} {}", r.epoch, r.lr, loss_terms(r)));
        }
        DemoEvent::Train(Event::Warning(w)) => note(&bar, format!("warning: {w}")),
        DemoEvent::Train(_) => {}
    })?;
    bar.finish_and_clear();
    say_raw!(
        "{}",
        std::fs::read_to_string(opts.out.join("metrics.txt")).unwrap_or_default()
    );
    say!(
        "demo done in {:.1} min: {} steps (of {} planned), held-out mAP@0.25 {:.4}, mAP@0.5 {:.4}\nreport: {}",
        s.seconds / 60.0,
        s.steps,
        s.planned_steps,
        s.map[0],
        s.map[1],
        s.report.display()
    );
    Ok(())
}

/// `go-n3rdet ablate`: the plan and its time estimate, one progress bar per run, a line per finished run, the
/// table at the end.
pub fn cmd_ablate(a: AblateArgs) -> Result<()> {
    let opts = AblateOptions {
        out: a.out,
        rows: a.rows.split(',').map(|r| r.trim().to_string()).collect(),
        seeds: a.seeds,
        steps: a.steps,
        scenes: a.scenes,
        views: a.views,
        base: a.base,
        data_seed: a.data_seed,
        pretrain_steps: a.pretrain_steps,
    };
    let bar = progress_bar("{prefix} {bar:30} {pos}/{len} steps  {elapsed} (eta {eta})");
    let t = Instant::now();
    let comm = processes()?;
    let comm = comm.as_ref();
    let rank = if comm.size() > 1 {
        format!(" rank {}", comm.rank())
    } else {
        String::new()
    };
    let stamp = || format!("[{:>5.0} s{rank}]", t.elapsed().as_secs_f64());
    run_shared(comm, || ablate_with(&opts, comm, &bar, &stamp))?;
    bar.finish_and_clear();
    if comm.is_root() {
        say_raw!(
            "{}",
            std::fs::read_to_string(opts.out.join("table.md")).unwrap_or_default()
        );
        say!("wrote {}", opts.out.join("table.md").display());
    }
    Ok(())
}

/// The ablation on the processes `comm`, each reporting its runs.
fn ablate_with(
    opts: &AblateOptions,
    comm: &dyn Collective,
    bar: &indicatif::ProgressBar,
    stamp: &dyn Fn() -> String,
) -> Result<()> {
    go_n3rdet::ablate::run_shared(opts, comm, &mut |e| match e {
        AblateEvent::Phase(p) => note(bar, format!("{} {p}", stamp())),
        AblateEvent::Plan {
            todo,
            total,
            seconds,
        } => note(
            bar,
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
                bar,
                format!("{} run {}/{total}: {row}, seed {seed}", stamp(), index + 1),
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
        AblateEvent::Train(Event::Warning(w)) => note(bar, format!("warning: {w}")),
        AblateEvent::Train(Event::Note(n)) => note(bar, format!("  {n}")),
        AblateEvent::Train(_) => {}
        AblateEvent::Done(r) => note(
            bar,
            format!(
                "  {} seed {}: mAP@0.25 {:.4}, mAP@0.5 {:.4}, {:.2} s/step",
                r.row, r.seed, r.map[0], r.map[1], r.seconds_per_step
            ),
        ),
    })?;
    Ok(())
}
