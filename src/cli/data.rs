//! Data verbs: `synth` (generate rooms), `check` (validate a data set) and `show-scene` (a contact sheet).

use std::path::PathBuf;
use std::time::Instant;

use clap::Args;
use go_n3rdet::data::check::{Severity, check_dataset};
use go_n3rdet::data::io::write_atomic;
use go_n3rdet::data::read_scene;
use go_n3rdet::data::synth::{SynthOptions, generate};
use go_n3rdet::error::{Error, Result};
use go_n3rdet::viz::preview::scene_preview;

use super::{LayoutArg, layout_of, progress_bar};

/// Flags of `synth`.
#[derive(Args)]
pub struct SynthArgs {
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
}

/// Flags of `check`.
#[derive(Args)]
pub struct CheckArgs {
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
}

/// Flags of `show-scene`.
#[derive(Args)]
pub struct ShowSceneArgs {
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
}

/// `WxH` as (width, height).
fn parse_size(s: &str) -> Result<(usize, usize)> {
    let bad = || Error::msg(format!("--size '{s}' must look like 320x240"));
    let (w, h) = s.split_once(['x', 'X']).ok_or_else(bad)?;
    Ok((
        w.trim().parse().map_err(|_| bad())?,
        h.trim().parse().map_err(|_| bad())?,
    ))
}

/// `go-n3rdet synth`: the rooms, with a progress bar, then the scene names per split.
pub fn cmd_synth(a: SynthArgs) -> Result<()> {
    let (width, height) = parse_size(&a.size)?;
    let opts = SynthOptions {
        scenes: a.scenes,
        views: a.views,
        seed: a.seed,
        width,
        height,
        layout: a.layout.into(),
        splits: a
            .split
            .split(',')
            .map(|s| s.trim().to_string())
            .filter(|s| !s.is_empty())
            .collect(),
    };
    let bar = progress_bar("synth {bar:30} {pos}/{len} scenes  {elapsed} (eta {eta})");
    bar.set_length(a.scenes as u64);
    let t = Instant::now();
    let made = generate(&a.out, &opts, &|done, _| bar.set_position(done as u64))?;
    bar.finish_and_clear();
    let secs = t.elapsed().as_secs_f64();
    let mpix = (a.scenes * a.views * width * height) as f64 / 1e6;
    say!(
        "wrote {} scenes x {} views ({width}x{height}) to {} in {secs:.1} s ({:.1} Mpixel/s)",
        made.len(),
        a.views,
        a.out.display(),
        mpix / secs
    );
    for sp in &opts.splits {
        let names: Vec<&str> = made
            .iter()
            .filter(|s| &s.split == sp)
            .map(|s| s.name.as_str())
            .collect();
        say!("  {sp}: {}", names.join(" "));
    }
    Ok(())
}

/// `go-n3rdet check`: the per-scene summary, every finding with its file, and exit 1 on errors.
pub fn cmd_check(a: CheckArgs) -> Result<()> {
    let root = &a.data;
    let layout = layout_of(a.layout, root);
    let bar = progress_bar("{bar:30} {pos}/{len} scenes  {elapsed} (eta {eta})");
    let report = check_dataset(root, layout, &a.split, true, &|done, total| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    })?;
    bar.finish_and_clear();
    for f in &report.split_findings {
        say!("{f}");
    }
    for s in &report.scenes {
        let (e, w) = (s.count(Severity::Error), s.count(Severity::Warning));
        let status = match (e, w) {
            (0, 0) => "ok".to_string(),
            _ => format!("{e} error(s), {w} warning(s)"),
        };
        say!(
            "{} ({}): {} frames, {} boxes: {status}",
            s.scene,
            s.splits.join(", "),
            s.frames,
            s.boxes
        );
        for f in &s.findings {
            say!("  {f}");
        }
    }
    if let Some(p) = &a.json {
        let text = serde_json::to_string_pretty(&report).map_err(|e| Error::msg(e.to_string()))?;
        write_atomic(p, text.as_bytes())?;
    }
    let (e, w) = (
        report.count(Severity::Error),
        report.count(Severity::Warning),
    );
    say!(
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

/// `go-n3rdet show-scene`: views with their GT boxes and a bird's-eye plot in one PNG.
pub fn cmd_show_scene(a: ShowSceneArgs) -> Result<()> {
    let layout = layout_of(a.layout, &a.data);
    let s = read_scene(&a.data, &a.scene, layout)?;
    for w in &s.warnings {
        eprintln!("warning: {w}");
    }
    scene_preview(&s, a.views)?.save_png(&a.out)?;
    say!(
        "wrote {} ({} frames, {} boxes)",
        a.out.display(),
        s.frames.len(),
        s.boxes.len()
    );
    Ok(())
}
