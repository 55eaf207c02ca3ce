//! The verbs of the `go-n3rdet` command line, one module per area. Each verb is an `…Args` struct (its flags,
//! documented for `--help`) and a `cmd_…` function; this file holds what several verbs share: the layout and
//! dtype flags, progress bars, and loading a checkpoint's model.

/// `println!` for the verbs' output: when stdout is closed early (piped into `head`), the process ends quietly
/// with status 0 instead of panicking on the broken pipe.
macro_rules! say {
    ($($t:tt)*) => { $crate::cli::write_stdout(format_args!($($t)*), true) };
}

/// `print!` with the same broken-pipe handling as [`say!`].
macro_rules! say_raw {
    ($($t:tt)*) => { $crate::cli::write_stdout(format_args!($($t)*), false) };
}

pub mod data;
pub mod interchange;
pub mod model;
pub mod train;

use std::path::Path;

use clap::ValueEnum;
use go_n3rdet::data::{Layout, detect_layout};
use go_n3rdet::error::Result;
use go_n3rdet::model::detector::Detector;
use go_n3rdet::train::checkpoint::{self, Checkpoint};
use go_n3rdet::train::collective::{Collective, Single};
use go_n3rdet::train::trainer::StepReport;
use indicatif::{ProgressBar, ProgressStyle};

/// `--layout`: the on-disk data layout.
#[derive(Clone, Copy, ValueEnum)]
pub enum LayoutArg {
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

/// `--dtype`: the element type of a run or a file.
#[derive(Clone, Copy, ValueEnum, PartialEq, Eq)]
pub enum DtypeArg {
    F32,
    F64,
}

/// Writes to stdout (and a newline when `newline`); a closed pipe ends the process with status 0, any other
/// write error with status 1.
pub fn write_stdout(args: std::fmt::Arguments, newline: bool) {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    let written = out.write_fmt(args).and_then(|_| {
        if newline {
            out.write_all(b"\n")
        } else {
            Ok(())
        }
    });
    if let Err(e) = written {
        if e.kind() == std::io::ErrorKind::BrokenPipe {
            std::process::exit(0);
        }
        eprintln!("error: cannot write to stdout: {e}");
        std::process::exit(1);
    }
}

/// The layout asked for, or the one detected from the data root's contents.
pub fn layout_of(arg: Option<LayoutArg>, root: &Path) -> Layout {
    arg.map(Layout::from).unwrap_or_else(|| detect_layout(root))
}

/// A progress bar with `template` (indicatif syntax); it hides itself when stderr is not a terminal.
pub fn progress_bar(template: &str) -> ProgressBar {
    let bar = ProgressBar::new(0);
    bar.set_style(ProgressStyle::with_template(template).expect("template"));
    bar
}

/// A line above the progress bar, or on stderr when there is no terminal (the bar is hidden then).
pub fn note(bar: &ProgressBar, line: String) {
    if bar.is_hidden() {
        eprintln!("{line}");
    } else {
        bar.println(line);
    }
}

/// A step's loss terms for a progress message: `cls=0.123 center=…` (the `_loss` suffixes dropped).
pub fn loss_terms(r: &StepReport) -> String {
    r.losses
        .iter()
        .map(|(n, v)| format!("{}={v:.3}", n.trim_end_matches("_loss")))
        .collect::<Vec<_>>()
        .join(" ")
}

/// The processes of this run: the ranks of an MPI job when an MPI launcher started this binary and it was
/// built with the `mpi` feature, else this process alone.
pub fn processes() -> Result<Box<dyn Collective>> {
    #[cfg(feature = "mpi")]
    if go_n3rdet::train::mpi::launched_by_mpi() {
        return Ok(Box::new(go_n3rdet::train::mpi::MpiWorld::init()?));
    }
    Ok(Box::new(Single))
}

/// Runs `job` on the processes `comm`. With more than one, a failure ends every rank (`MPI_Abort`), since
/// the others may be waiting for this one in an exchange; the error is printed first, with the rank.
pub fn run_shared<R>(comm: &dyn Collective, job: impl FnOnce() -> Result<R>) -> Result<R> {
    match job() {
        Err(e) if comm.size() > 1 => {
            eprintln!("error ({}): {e}", comm.describe());
            comm.abort(1)
        }
        r => r,
    }
}

/// What `info` says about multi-process training.
pub fn mpi_info() -> String {
    #[cfg(feature = "mpi")]
    return format!(
        "built with the mpi feature: {} (start with mpirun or srun)",
        go_n3rdet::train::mpi::library()
    );
    #[cfg(not(feature = "mpi"))]
    "not built (cargo build --release --features mpi; README \"Training on a cluster\")".to_string()
}

/// A checkpoint and the model its config describes.
pub fn load_model(path: &Path) -> Result<(Checkpoint<f32>, Detector)> {
    let ck = checkpoint::load::<f32>(path)?;
    let (det, _) = Detector::new::<f32>(&ck.config, 0);
    Ok((ck, det))
}
