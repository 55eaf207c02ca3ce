//! Moving models and numbers between go-n3rdet and other backends (docs/decisions.md, "Interchange and traces").
//!
//! - Weights files: every parameter and buffer under its mmdet3d / NeRF-Det `state_dict` name
//!   (`backbone.layer1.0.conv1.weight`, `neck.lateral_convs.0.conv.weight`, `neck_3d.down_layer_0.0.conv1.conv.weight`,
//!   `bbox_head.conv_cls.weight`, `bbox_head.scales.0.scale`, ...; PEOM, which the public code lacks, under
//!   `volume.peom.*`), safetensors, with the config as TOML in the metadata.
//! - Traces: the named inputs, parameters, intermediate tensors, losses and gradients of one training-mode
//!   forward/backward pass on a generated scene, for a fixed seed, to compare another backend layer by layer.

use std::collections::HashMap;
use std::path::Path;

use crate::config::Config;
use crate::data::pipeline::{ViewBatch, prepare};
use crate::error::{Error, Result};
use crate::model::detector::Detector;
use crate::nn::weights::{FileDtype, NamedArray, encode_safetensors, load_prefixed};
use crate::nn::{Ctx, ParamStore};
use crate::tensor::{Float, Tensor};

/// The `format` metadata of weights files.
pub const WEIGHTS_FORMAT: &str = "go-n3rdet-weights-1";
/// The `format` metadata of traces.
pub const TRACE_FORMAT: &str = "go-n3rdet-trace-2";

fn named<T: Float>(name: impl Into<String>, t: &Tensor<T>) -> NamedArray {
    NamedArray {
        name: name.into(),
        shape: t.shape().to_vec(),
        data: t.to_f64_vec(),
    }
}

/// Writes parameters and buffers under their reference names (atomically).
pub fn export_weights<T: Float>(
    store: &ParamStore<T>,
    config: &Config,
    path: &Path,
    dtype: FileDtype,
) -> Result<usize> {
    let arrays: Vec<NamedArray> = store
        .entries()
        .iter()
        .map(|e| named(e.name.clone(), &e.value))
        .collect();
    let meta = HashMap::from([
        ("format".to_string(), WEIGHTS_FORMAT.to_string()),
        ("config".to_string(), config.to_toml()),
    ]);
    crate::data::io::write_atomic(path, &encode_safetensors(&arrays, dtype, &meta)?)?;
    Ok(arrays.len())
}

/// Builds the model of `config` and fills every parameter and buffer from a weights file with reference names
/// (`num_batches_tracked` may be absent); missing, unexpected and mis-shaped tensors are reported together.
pub fn import_weights<T: Float>(config: &Config, path: &Path) -> Result<ParamStore<T>> {
    let (_, mut store) = Detector::new::<T>(config, 0);
    load_prefixed(&mut store, path, "", &[])?;
    Ok(store)
}

/// A scene for traces: one generated room with 8 views at the config's image size.
pub fn trace_scene(config: &Config, seed: u64, dir: &Path) -> Result<crate::data::Scene> {
    use crate::data::synth::{SynthOptions, generate};
    let [w, h] = config.data.image_size;
    let opts = SynthOptions {
        scenes: 1,
        views: config.data.n_images.max(8),
        seed,
        width: w,
        height: h,
        layout: crate::data::Layout::Scannet,
        splits: vec!["train".into()],
    };
    let made = generate(dir, &opts, &|_, _| {})?;
    crate::data::scannet::read_scene(dir, &made[0].name)
}

/// One forward/backward pass in training mode: the named tensors of a trace, in a fixed order.
pub fn trace_tensors<T: Float>(
    config: &Config,
    seed: u64,
    batch: &ViewBatch,
) -> Result<Vec<NamedArray>> {
    trace_tensors_with::<T>(config, seed, batch, None)
}

/// [`trace_tensors`] starting from the tensors of the weights file `weights` (a trained checkpoint, say) instead
/// of the seeded initialisation, loaded by name ([`crate::nn::weights::load_matching`]: entries the file lacks
/// or has in another shape, as after a row that changes a layer, keep their seeded values; they are said on
/// stderr).
pub fn trace_tensors_with<T: Float>(
    config: &Config,
    seed: u64,
    batch: &ViewBatch,
    weights: Option<&Path>,
) -> Result<Vec<NamedArray>> {
    let (det, mut store) = Detector::new::<T>(config, seed);
    if let Some(w) = weights {
        let r = crate::nn::weights::load_matching(&mut store, w)?;
        let seeded = r.missing.len() + r.misshaped.len();
        if seeded > 0 {
            eprintln!(
                "{}: loaded {} tensors; {seeded} keep their seeded values ({} not in the file, {} of \
                 another shape)",
                r.path,
                r.loaded,
                r.missing.len(),
                r.misshaped.len()
            );
        }
    }
    // the pass of training step 0 (schedules inside the model, such as the gate's warm-up, at their start)
    let ctx = Ctx::new(&store, true).at_step(0).recording_draws();
    let out = det.forward(&ctx, batch);
    let total = out.total_loss();
    total.backward();
    let draws = ctx.draws.map(|d| d.values.into_inner()).unwrap_or_default();
    let mut arrays = vec![
        named("input.images", &batch.images),
        named("input.colors", &batch.colors),
        NamedArray {
            name: "input.origin".into(),
            shape: vec![3],
            data: batch.origin.to_vec(),
        },
        NamedArray {
            name: "input.projection".into(),
            shape: vec![batch.cameras.len(), 4, 4],
            data: batch
                .cameras
                .iter()
                .flat_map(|c| {
                    let m = c.intrinsic * c.world_to_cam();
                    (0..16).map(move |i| m[(i / 4, i % 4)])
                })
                .collect(),
        },
        NamedArray {
            name: "input.gt_boxes".into(),
            shape: vec![batch.boxes.len(), 7],
            data: batch
                .boxes
                .iter()
                .flat_map(|b| {
                    let mut v = b.center.to_vec();
                    v.extend_from_slice(&b.size);
                    v.push(b.label as f64);
                    v
                })
                .collect(),
        },
    ];
    for (name, shape, data) in draws {
        arrays.push(NamedArray {
            name: format!("input.{name}"),
            shape,
            data,
        });
    }
    for e in store.entries() {
        arrays.push(named(format!("param.{}", e.name), &e.value));
    }
    for (n, t) in &out.intermediates {
        arrays.push(named(format!("act.{n}"), t));
    }
    for (n, l) in &out.losses {
        arrays.push(named(format!("loss.{n}"), l));
    }
    arrays.push(named("loss.total", &total));
    for e in store.entries().iter().filter(|e| e.trainable) {
        if let Some(g) = e.value.grad() {
            arrays.push(named(format!("grad.{}", e.name), &g));
        }
    }
    Ok(arrays)
}

/// `go-n3rdet trace`: generates a scene from `seed`, runs one pass with parameters initialised from `seed`, and
/// writes the trace (in the run's element type) atomically. Returns the number of tensors.
pub fn write_trace<T: Float>(config: &Config, seed: u64, path: &Path) -> Result<usize> {
    write_trace_with::<T>(config, seed, path, None)
}

/// [`write_trace`] starting from the tensors of the weights file `weights` ([`trace_tensors_with`]).
pub fn write_trace_with<T: Float>(
    config: &Config,
    seed: u64,
    path: &Path,
    weights: Option<&Path>,
) -> Result<usize> {
    let dir = tempfile_dir()?;
    let scene = trace_scene(config, seed, &dir)?;
    let batch = prepare(&scene, &config.data, seed, true)?;
    let arrays = trace_tensors_with::<T>(config, seed, &batch, weights)?;
    let _ = std::fs::remove_dir_all(&dir);
    let meta = HashMap::from([
        ("format".to_string(), TRACE_FORMAT.to_string()),
        ("config".to_string(), config.to_toml()),
        ("seed".to_string(), seed.to_string()),
        ("dtype".to_string(), T::NAME.to_string()),
        ("scene".to_string(), scene.name.clone()),
        (
            "image_hw".to_string(),
            format!("{} {}", batch.image_hw.0, batch.image_hw.1),
        ),
        (
            "order".to_string(),
            arrays
                .iter()
                .map(|a| a.name.as_str())
                .collect::<Vec<_>>()
                .join("\n"),
        ),
    ]);
    let dtype = if T::NAME == "f64" {
        FileDtype::F64
    } else {
        FileDtype::F32
    };
    crate::data::io::write_atomic(path, &encode_safetensors(&arrays, dtype, &meta)?)?;
    Ok(arrays.len())
}

fn tempfile_dir() -> Result<std::path::PathBuf> {
    let d = std::env::temp_dir().join(format!(
        "go-n3rdet-trace-{}-{}",
        std::process::id(),
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos())
    ));
    std::fs::create_dir_all(&d).map_err(|e| Error::at(&d, format!("cannot create: {e}")))?;
    Ok(d)
}

/// How one tensor of two traces compares (`go-n3rdet compare`).
#[derive(Clone, Debug, serde::Serialize)]
pub struct TensorDiff {
    /// Tensor name.
    pub name: String,
    /// Shape in A.
    pub shape_a: Vec<usize>,
    /// Shape in B.
    pub shape_b: Vec<usize>,
    /// The absolute tolerance it was held to.
    pub atol: f64,
    /// Max |a − b|.
    pub max_abs: f64,
    /// Max |a − b| / |b| over elements with b ≠ 0.
    pub max_rel: f64,
    /// Share of elements with |a − b| > atol + rtol·|b|.
    pub outside: f64,
    /// Max distance in units in the last place, when both traces have the same element type.
    pub max_ulp: Option<u64>,
    /// Outside the tolerance (any element outside, or the shapes differ).
    pub exceeds: bool,
}

/// Two traces compared tensor by tensor, in data-flow order.
#[derive(Clone, Debug, serde::Serialize)]
pub struct TraceComparison {
    /// Element types of A and B (`f32`, `f64`, or `?` when not a trace).
    pub dtypes: (String, String),
    /// Relative and absolute tolerance.
    pub rtol: f64,
    /// Absolute tolerance.
    pub atol: f64,
    /// Every tensor present in both.
    pub tensors: Vec<TensorDiff>,
    /// The first tensor, in data-flow order, outside the tolerance.
    pub first_divergence: Option<String>,
    /// Names only in A.
    pub only_in_a: Vec<String>,
    /// Names only in B.
    pub only_in_b: Vec<String>,
}

/// The position of a value on the line of representable numbers of its type, so that adjacent values differ
/// by 1 (signed magnitude made monotonic).
fn ulp_index(x: f64, f32_type: bool) -> i128 {
    if f32_type {
        let u = (x as f32).to_bits();
        let m = (u & 0x7fff_ffff) as i128;
        if u >> 31 == 1 { -m } else { m }
    } else {
        let u = x.to_bits();
        let m = (u & 0x7fff_ffff_ffff_ffff) as i128;
        if u >> 63 == 1 { -m } else { m }
    }
}

/// Compares every tensor that two traces share (A against the reference B): element `i` is outside the tolerance
/// when |a − b| > `atol` + `rtol`·|b| (NumPy's `allclose`). The order is A's recorded data flow (inputs,
/// parameters, activations, losses, gradients), or by name prefix in that order for files without one.
pub fn compare_traces(a: &Path, b: &Path, rtol: f64, atol: f64) -> Result<TraceComparison> {
    compare_traces_with(a, b, rtol, atol, &[])
}

/// The absolute tolerance of tensor `name`: that of the longest prefix in `atol_for` it starts with, else
/// `atol`.
pub fn atol_of(name: &str, atol: f64, atol_for: &[(String, f64)]) -> f64 {
    atol_for
        .iter()
        .filter(|(p, _)| name.starts_with(p.as_str()))
        .max_by_key(|(p, _)| p.len())
        .map_or(atol, |(_, t)| *t)
}

/// [`compare_traces`] with an absolute tolerance per group of tensors: `atol_for` holds (name prefix, atol)
/// pairs ([`atol_of`]), for groups whose values cross zero (docs/trace-format.md, "Checking another backend").
pub fn compare_traces_with(
    a: &Path,
    b: &Path,
    rtol: f64,
    atol: f64,
    atol_for: &[(String, f64)],
) -> Result<TraceComparison> {
    let (ta, ma) = crate::nn::weights::read_safetensors(a)?;
    let (tb, mb) = crate::nn::weights::read_safetensors(b)?;
    let dtype = |m: &HashMap<String, String>| m.get("dtype").cloned().unwrap_or_else(|| "?".into());
    let (da, db) = (dtype(&ma), dtype(&mb));
    let same_type = da == db && (da == "f32" || da == "f64");
    let rank = |n: &str| {
        ["input.", "param.", "act.", "loss.", "grad."]
            .iter()
            .position(|p| n.starts_with(p))
            .unwrap_or(5)
    };
    let mut order: Vec<String> = match ma.get("order") {
        Some(o) => o.lines().map(String::from).collect(),
        None => ta.iter().map(|t| t.name.clone()).collect(),
    };
    if !ma.contains_key("order") {
        order.sort_by(|x, y| (rank(x), x).cmp(&(rank(y), y)));
    }
    let by_b: HashMap<&str, &NamedArray> = tb.iter().map(|t| (t.name.as_str(), t)).collect();
    let by_a: HashMap<&str, &NamedArray> = ta.iter().map(|t| (t.name.as_str(), t)).collect();
    let mut tensors = Vec::new();
    let mut only_in_a = Vec::new();
    for name in &order {
        let Some(x) = by_a.get(name.as_str()) else {
            continue;
        };
        let Some(y) = by_b.get(name.as_str()) else {
            only_in_a.push(name.clone());
            continue;
        };
        let atol = atol_of(name, atol, atol_for);
        let mut d = TensorDiff {
            name: name.clone(),
            shape_a: x.shape.clone(),
            shape_b: y.shape.clone(),
            atol,
            max_abs: 0.0,
            max_rel: 0.0,
            outside: 0.0,
            max_ulp: same_type.then_some(0),
            exceeds: x.shape != y.shape,
        };
        if !d.exceeds {
            let mut out = 0usize;
            for (&p, &q) in x.data.iter().zip(&y.data) {
                let e = (p - q).abs();
                // NaN errors count as outside (`within` is false for them); equal values never do
                let within = e <= atol + rtol * q.abs();
                let bad = !within && p != q;
                out += bad as usize;
                d.max_abs = d.max_abs.max(if e.is_nan() { f64::INFINITY } else { e });
                if q != 0.0 {
                    d.max_rel = d.max_rel.max(e / q.abs());
                }
                if let Some(u) = d.max_ulp.as_mut() {
                    let f32_type = da == "f32";
                    let dist = (ulp_index(p, f32_type) - ulp_index(q, f32_type)).unsigned_abs();
                    *u = (*u).max(dist.min(u64::MAX as u128) as u64);
                }
            }
            d.outside = out as f64 / x.data.len().max(1) as f64;
            d.exceeds = out > 0;
        }
        tensors.push(d);
    }
    let mut only_in_b: Vec<String> = tb
        .iter()
        .filter(|t| !by_a.contains_key(t.name.as_str()))
        .map(|t| t.name.clone())
        .collect();
    only_in_b.sort_by(|x, y| (rank(x), x).cmp(&(rank(y), y)));
    let first_divergence = tensors.iter().find(|t| t.exceeds).map(|t| t.name.clone());
    Ok(TraceComparison {
        dtypes: (da, db),
        rtol,
        atol,
        tensors,
        first_divergence,
        only_in_a,
        only_in_b,
    })
}
