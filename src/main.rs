//! The `go-n3rdet` command line: the verbs and where each lives. Every verb is a flags struct and a `cmd_…`
//! function in `src/cli/` (data, training, model, interchange).

#[macro_use]
mod cli;

use clap::{Parser, Subcommand};
use cli::data::{CheckArgs, ShowSceneArgs, SynthArgs, cmd_check, cmd_show_scene, cmd_synth};
use cli::interchange::{
    CompareArgs, ExportArgs, ImportArgs, TraceArgs, cmd_compare, cmd_export, cmd_import, cmd_trace,
};
use cli::model::{EvalArgs, PredictArgs, RenderArgs, cmd_eval, cmd_predict, cmd_render};
use cli::train::{AblateArgs, DemoArgs, TrainArgs, cmd_ablate, cmd_demo, cmd_train};
use go_n3rdet::config::Config;
use go_n3rdet::error::Result;
use go_n3rdet::sysinfo::{build_profile, simd_level};

/// Large freed buffers are reused instead of being returned to the system (`kernels::alloc`).
#[global_allocator]
static GLOBAL: go_n3rdet::kernels::alloc::RecyclingAllocator =
    go_n3rdet::kernels::alloc::RecyclingAllocator;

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

#[derive(Subcommand)]
enum Cmd {
    /// Print the thread count, the detected SIMD level and the build profile.
    Info,
    /// Print a preset's TOML (to copy and edit), or validate a config file and print it normalised; the
    /// parameter count on stderr.
    Config {
        /// Preset name (tiny, imvoxelnet-r50) or a TOML file.
        preset: String,
    },
    /// Generate synthetic furnished rooms with posed RGB-D views in the ScanNet or ARKitScenes layout.
    Synth(SynthArgs),
    /// Validate a data set before training: every scene of every split, every image fully decoded, poses,
    /// intrinsics, boxes, classes, frame counts and split lists. Exits 1 on errors (warnings alone exit 0).
    Check(CheckArgs),
    /// Draw a contact sheet of a scene's views with its GT boxes and a bird's-eye plot.
    ShowScene(ShowSceneArgs),
    /// Train a detector on the train split of a data root (resumable; see the run directory's files).
    Train(TrainArgs),
    /// Everything on defaults: synthetic rooms -> training of `small` from scratch -> held-out mAP -> pictures.
    Demo(DemoArgs),
    /// The paper's ablations (Tables 3-5) on generated rooms: rows x seeds trained for equal steps, evaluated on
    /// a held-out split; writes OUT/table.md, table.json and ablation.png. Resumes when run again.
    Ablate(AblateArgs),
    /// Evaluate a checkpoint on a split: per-class AP and recall at IoU 0.25 and 0.5, mAP, mAR.
    Eval(EvalArgs),
    /// Detect objects in one scene: boxes as JSON, detections drawn on source views with a bird's-eye plot.
    Predict(PredictArgs),
    /// Render a novel view of a scene with the NeRF branch beside its ground truth (RGB and depth).
    Render(RenderArgs),
    /// Write a checkpoint's parameters and buffers under mmdet3d / NeRF-Det names (safetensors).
    Export(ExportArgs),
    /// Build a checkpoint from a weights file with mmdet3d / NeRF-Det names and a config.
    Import(ImportArgs),
    /// Dump named inputs, parameters, activations, losses and gradients of one training pass on a generated
    /// scene (safetensors), for comparing another backend layer by layer.
    Trace(TraceArgs),
    /// Compare two traces tensor by tensor (A against the reference B), in data-flow order: max abs / rel error,
    /// share outside tolerance, ULP distance, the first divergence, and tensors missing on either side. Exits 1
    /// when a tensor exceeds the tolerance or shapes differ.
    Compare(CompareArgs),
}

fn run(cmd: Cmd) -> Result<()> {
    match cmd {
        Cmd::Info => {
            say!("go-n3rdet {}", env!("CARGO_PKG_VERSION"));
            say!("threads: {}", rayon::current_num_threads());
            say!("simd: {}", simd_level());
            say!("f32 gemm: {}", go_n3rdet::kernels::gemm::gemm_kernel_name());
            say!(
                "elementwise loops: {}",
                go_n3rdet::kernels::simd::Isa::detected().name()
            );
            say!("profile: {}", build_profile());
            say!("mpi: {}", cli::mpi_info());
            say!("environment knobs (docs/architecture.md, \"Tuning\"):");
            for (k, v) in go_n3rdet::kernels::tuning::report() {
                say!("  {}={v}  [{}] {}", k.var, k.values, k.about);
            }
            say!("per-shape rules of the conv paths and the GEMM (src/kernels/tuning.rs):");
            for (name, v) in go_n3rdet::kernels::tuning::rules() {
                say!("  {name} = {v}");
            }
            Ok(())
        }
        Cmd::Config { preset } => {
            let cfg = Config::load(&preset)?;
            match Config::preset_text(&preset) {
                Some(text) => say_raw!("{text}"),
                None => say_raw!("{}", cfg.to_toml()),
            }
            // on stderr, so that the TOML can be redirected to a file as it is
            let (_, store) = go_n3rdet::model::detector::Detector::new::<f32>(&cfg, 0);
            let (trainable, all) = store.count();
            eprintln!(
                "{}: {all} parameters, {trainable} of them trainable",
                cfg.name
            );
            Ok(())
        }
        Cmd::Synth(a) => cmd_synth(a),
        Cmd::Check(a) => cmd_check(a),
        Cmd::ShowScene(a) => cmd_show_scene(a),
        Cmd::Train(a) => cmd_train(a),
        Cmd::Demo(a) => cmd_demo(a),
        Cmd::Ablate(a) => cmd_ablate(a),
        Cmd::Eval(a) => cmd_eval(a),
        Cmd::Predict(a) => cmd_predict(a),
        Cmd::Render(a) => cmd_render(a),
        Cmd::Export(a) => cmd_export(a),
        Cmd::Import(a) => cmd_import(a),
        Cmd::Trace(a) => cmd_trace(a),
        Cmd::Compare(a) => cmd_compare(a),
    }
}

fn main() {
    let cli = Cli::parse();
    if let Err(e) = go_n3rdet::kernels::tuning::check_environment() {
        eprintln!("error: {e}");
        std::process::exit(2);
    }
    if let Some(t) = cli.threads
        && let Err(e) = rayon::ThreadPoolBuilder::new()
            .num_threads(t)
            .build_global()
    {
        eprintln!("error: could not start {t} threads: {e}");
        std::process::exit(2);
    }
    if let Err(e) = run(cli.cmd) {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
