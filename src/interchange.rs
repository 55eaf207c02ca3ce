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
pub const TRACE_FORMAT: &str = "go-n3rdet-trace-1";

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
    let (det, store) = Detector::new::<T>(config, seed);
    let ctx = Ctx::new(&store, true);
    let out = det.forward(&ctx, batch);
    let total = out.total_loss();
    total.backward();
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
    let dir = tempfile_dir()?;
    let scene = trace_scene(config, seed, &dir)?;
    let batch = prepare(&scene, &config.data, seed, true)?;
    let arrays = trace_tensors::<T>(config, seed, &batch)?;
    let _ = std::fs::remove_dir_all(&dir);
    let meta = HashMap::from([
        ("format".to_string(), TRACE_FORMAT.to_string()),
        ("config".to_string(), config.to_toml()),
        ("seed".to_string(), seed.to_string()),
        ("dtype".to_string(), T::NAME.to_string()),
        ("scene".to_string(), scene.name.clone()),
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
