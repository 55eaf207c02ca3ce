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
    /// Worker threads (default: all cores).
    #[arg(long, global = true)]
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

fn detect_layout(root: &std::path::Path) -> Layout {
    if root.join("posed_images").is_dir() {
        Layout::Scannet
    } else {
        Layout::Arkit
    }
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
            let bar = indicatif::ProgressBar::new(scenes as u64);
            bar.set_style(
                indicatif::ProgressStyle::with_template(
                    "synth {bar:30} {pos}/{len} scenes  {elapsed} (eta {eta})",
                )
                .expect("template"),
            );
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
        Cmd::ShowScene {
            data: root,
            scene,
            out,
            views,
            layout,
        } => {
            let layout = layout
                .map(Layout::from)
                .unwrap_or_else(|| detect_layout(&root));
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
