//! Verbs for other backends: `export` / `import` (weights under the reference's names), `trace` (every named
//! tensor of one training pass) and `compare` (two traces, tensor by tensor).

use std::path::PathBuf;

use clap::Args;
use go_n3rdet::SeededRng;
use go_n3rdet::config::Config;
use go_n3rdet::data::io::write_atomic;
use go_n3rdet::error::{Error, Result};
use go_n3rdet::interchange::{
    compare_traces_with, export_weights, import_weights, write_trace_with,
};
use go_n3rdet::nn::weights::FileDtype;
use go_n3rdet::train::checkpoint::{self, RunState};
use go_n3rdet::train::optim::{AdamW, AdamWConfig};

use super::DtypeArg;

/// Flags of `export`.
#[derive(Args)]
pub struct ExportArgs {
    /// Checkpoint.
    #[arg(long)]
    checkpoint: PathBuf,
    /// Output weights file.
    #[arg(long)]
    out: PathBuf,
    /// Element type written.
    #[arg(long, value_enum, default_value = "f32")]
    dtype: DtypeArg,
}

/// Flags of `import`.
#[derive(Args)]
pub struct ImportArgs {
    /// Preset or TOML file describing the model.
    #[arg(long)]
    config: String,
    /// Weights (safetensors, reference names).
    #[arg(long)]
    weights: PathBuf,
    /// Output checkpoint.
    #[arg(long)]
    out: PathBuf,
}

/// Flags of `trace`.
#[derive(Args)]
pub struct TraceArgs {
    /// Preset or TOML file [default: tiny, or the checkpoint's config with `--checkpoint`].
    #[arg(long)]
    config: Option<String>,
    /// Seed of the scene, the view choice and the initialisation.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output file.
    #[arg(long)]
    out: PathBuf,
    /// Element type.
    #[arg(long, value_enum, default_value = "f32")]
    dtype: DtypeArg,
    /// Apply an `ablate` row's switches to the config first (docs/decisions.md, "Ablation rows").
    #[arg(long)]
    row: Option<String>,
    /// Start from a checkpoint's parameters instead of the seeded initialisation, loaded by name as `train
    /// --init` does; its config is used unless `--config` is given.
    #[arg(long)]
    checkpoint: Option<PathBuf>,
}

/// Flags of `compare`.
#[derive(Args)]
pub struct CompareArgs {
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
    /// The absolute tolerance of one group of tensors, PREFIX=ATOL (repeatable; the longest matching prefix
    /// wins), e.g. `--atol-for grad.=1e-10`.
    #[arg(long, value_parser = parse_atol_for)]
    atol_for: Vec<(String, f64)>,
    /// Also write the comparison as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
}

/// `PREFIX=ATOL` of `--atol-for`.
fn parse_atol_for(s: &str) -> std::result::Result<(String, f64), String> {
    let (p, v) = s
        .split_once('=')
        .ok_or_else(|| format!("'{s}' is not PREFIX=ATOL"))?;
    let v: f64 = v
        .parse()
        .map_err(|_| format!("'{v}' in '{s}' is not a number"))?;
    if v.is_nan() || v < 0.0 {
        return Err(format!("the tolerance in '{s}' must be at least 0"));
    }
    Ok((p.to_string(), v))
}

/// `go-n3rdet export`: the checkpoint's tensors under mmdet3d / NeRF-Det names.
pub fn cmd_export(a: ExportArgs) -> Result<()> {
    let ck = checkpoint::load::<f64>(&a.checkpoint)?;
    let fd = match a.dtype {
        DtypeArg::F32 => FileDtype::F32,
        DtypeArg::F64 => FileDtype::F64,
    };
    let n = export_weights(&ck.store, &ck.config, &a.out, fd)?;
    say!("wrote {n} tensors to {}", a.out.display());
    Ok(())
}

/// `go-n3rdet import`: a step-0 checkpoint holding the given weights.
pub fn cmd_import(a: ImportArgs) -> Result<()> {
    let cfg = Config::load(&a.config)?;
    let store = import_weights::<f32>(&cfg, &a.weights)?;
    let opt = AdamW::new(AdamWConfig::from_train(&cfg.train), &store);
    let state = RunState {
        step: 0,
        epoch: 0,
        seed: 0,
        data_rng: SeededRng::new(0).state(),
    };
    checkpoint::save(&a.out, &cfg, &store, &opt, &state)?;
    say!(
        "imported {} tensors into {} (usable by eval, predict and export)",
        store.entries().len(),
        a.out.display()
    );
    Ok(())
}

/// `go-n3rdet trace`: one training pass on a generated scene, every named tensor written.
pub fn cmd_trace(a: TraceArgs) -> Result<()> {
    match a.dtype {
        DtypeArg::F32 => trace_as::<f32>(&a),
        DtypeArg::F64 => trace_as::<f64>(&a),
    }
}

/// `trace` in element type `T`: the config (`--config`, else the checkpoint's), the row, the weights.
fn trace_as<T: go_n3rdet::tensor::Float>(a: &TraceArgs) -> Result<()> {
    let mut cfg = match (&a.config, &a.checkpoint) {
        (Some(c), _) => Config::load(c)?,
        (None, Some(ck)) => checkpoint::config_of(ck)?,
        (None, None) => Config::load("tiny")?,
    };
    if let Some(row) = &a.row {
        cfg = go_n3rdet::ablate::row_config(&cfg, row)?;
    }
    let n = write_trace_with::<T>(&cfg, a.seed, &a.out, a.checkpoint.as_deref())?;
    say!("wrote {n} tensors to {}", a.out.display());
    Ok(())
}

/// `go-n3rdet compare`: one line per shared tensor, the first divergence, the missing names; exit 1 beyond
/// tolerance.
pub fn cmd_compare(a: CompareArgs) -> Result<()> {
    let (rtol, atol) = (a.rtol, a.atol);
    let c = compare_traces_with(&a.a, &a.b, rtol, atol, &a.atol_for)?;
    say!(
        "A = {} ({}), B = {} ({}); outside means |a - b| > {atol:e} + {rtol:e}·|b|",
        a.a.display(),
        c.dtypes.0,
        a.b.display(),
        c.dtypes.1
    );
    for (p, t) in &a.atol_for {
        say!("  with atol {t:e} for the tensors named {p}*");
    }
    say!(
        "{:<48} {:>18} {:>10} {:>10} {:>9} {:>10}",
        "tensor",
        "shape",
        "max abs",
        "max rel",
        "outside",
        "max ULP"
    );
    for t in &c.tensors {
        let shape = if t.shape_a == t.shape_b {
            format!("{:?}", t.shape_a)
        } else {
            format!("{:?} vs {:?}", t.shape_a, t.shape_b)
        };
        let ulp = t.max_ulp.map_or("-".to_string(), |u| u.to_string());
        say!(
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
            say!("only in {side} ({}): {}", names.len(), names.join(", "));
        }
    }
    if let Some(p) = &a.json {
        let text = serde_json::to_string_pretty(&c).map_err(|e| Error::msg(e.to_string()))?;
        write_atomic(p, text.as_bytes())?;
    }
    let n_bad = c.tensors.iter().filter(|t| t.exceeds).count();
    match &c.first_divergence {
        Some(first) => Err(Error::msg(format!(
            "{n_bad} of {} tensors exceed the tolerance; the first in data-flow order is {first}",
            c.tensors.len()
        ))),
        None => {
            say!("all {} shared tensors within tolerance", c.tensors.len());
            Ok(())
        }
    }
}
