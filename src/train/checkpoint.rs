//! Checkpoints in safetensors: every parameter and BN buffer under its dotted name, the AdamW moments under
//! `optimizer.exp_avg.<name>` / `optimizer.exp_avg_sq.<name>`, all in the run's element type (so a resumed run
//! continues bit for bit), and string metadata: format, step, epoch, optimiser step, seed, the data RNG state at
//! the start of the current epoch, and the config as TOML. Files are written atomically (temporary sibling +
//! rename); a directory keeps the newest N.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use crate::config::Config;
use crate::error::{Error, Result};
use crate::nn::ParamStore;
use crate::nn::weights::{FileDtype, NamedArray, encode_safetensors, read_safetensors};
use crate::tensor::{Float, RngState, Tensor};
use crate::train::optim::{AdamW, AdamWConfig, Moments};

/// The value of the `format` metadata key.
pub const FORMAT: &str = "go-n3rdet-checkpoint-1";
const M_PREFIX: &str = "optimizer.exp_avg.";
const V_PREFIX: &str = "optimizer.exp_avg_sq.";

/// Where a run stands.
#[derive(Clone, Debug, PartialEq)]
pub struct RunState {
    /// Optimiser steps completed.
    pub step: u64,
    /// Epoch of the next step.
    pub epoch: usize,
    /// The run's seed.
    pub seed: u64,
    /// Data RNG state at the start of `epoch` (the epoch's order and view seeds are drawn from it).
    pub data_rng: RngState,
}

/// A loaded checkpoint.
pub struct Checkpoint<T: Float> {
    /// The config it was trained with.
    pub config: Config,
    /// Parameters and buffers.
    pub store: ParamStore<T>,
    /// Optimiser moments by parameter name (empty for weights-only files).
    pub moments: HashMap<String, (Vec<T>, Vec<T>)>,
    /// Run position.
    pub state: RunState,
    /// Element type the file was written in.
    pub dtype: String,
}

fn file_dtype<T: Float>() -> FileDtype {
    if T::NAME == "f64" {
        FileDtype::F64
    } else {
        FileDtype::F32
    }
}

fn array<T: Float>(name: String, shape: &[usize], data: &[T]) -> NamedArray {
    NamedArray {
        name,
        shape: shape.to_vec(),
        data: data.iter().map(|v| v.as_f64()).collect(),
    }
}

/// Encodes a checkpoint.
pub fn encode<T: Float>(
    config: &Config,
    store: &ParamStore<T>,
    opt: &AdamW<T>,
    state: &RunState,
) -> Result<Vec<u8>> {
    let mut arrays: Vec<NamedArray> = store
        .entries()
        .iter()
        .map(|e| array(e.name.clone(), e.value.shape(), e.value.data()))
        .collect();
    for mo in &opt.moments {
        let shape = store.get(&mo.name).shape().to_vec();
        arrays.push(array(format!("{M_PREFIX}{}", mo.name), &shape, &mo.m));
        arrays.push(array(format!("{V_PREFIX}{}", mo.name), &shape, &mo.v));
    }
    let mut meta = HashMap::new();
    meta.insert("format".to_string(), FORMAT.to_string());
    meta.insert("dtype".to_string(), T::NAME.to_string());
    meta.insert("step".to_string(), state.step.to_string());
    meta.insert("epoch".to_string(), state.epoch.to_string());
    meta.insert("optimizer_step".to_string(), opt.step.to_string());
    meta.insert("seed".to_string(), state.seed.to_string());
    meta.insert(
        "data_rng".to_string(),
        serde_json::to_string(&state.data_rng).expect("rng state serialises"),
    );
    meta.insert("config".to_string(), config.to_toml());
    encode_safetensors(&arrays, file_dtype::<T>(), &meta)
}

/// Writes a checkpoint atomically.
pub fn save<T: Float>(
    path: &Path,
    config: &Config,
    store: &ParamStore<T>,
    opt: &AdamW<T>,
    state: &RunState,
) -> Result<()> {
    crate::data::io::write_atomic(path, &encode(config, store, opt, state)?)
}

fn meta_field<'a>(meta: &'a HashMap<String, String>, path: &Path, key: &str) -> Result<&'a str> {
    meta.get(key).map(String::as_str).ok_or_else(|| {
        Error::at(
            path,
            format!("not a go-n3rdet checkpoint: no '{key}' metadata"),
        )
    })
}

fn parse_meta<V: std::str::FromStr>(
    meta: &HashMap<String, String>,
    path: &Path,
    key: &str,
) -> Result<V> {
    meta_field(meta, path, key)?
        .parse()
        .map_err(|_| Error::at(path, format!("checkpoint metadata '{key}' is malformed")))
}

/// The config a checkpoint was trained with, from its header alone (the tensors are not read).
pub fn config_of(path: &Path) -> Result<Config> {
    let meta = crate::nn::weights::read_metadata(path)?;
    let format = meta_field(&meta, path, "format")?;
    if format != FORMAT {
        return Err(Error::at(
            path,
            format!("checkpoint format '{format}' is not {FORMAT}"),
        ));
    }
    Config::from_toml(
        meta_field(&meta, path, "config")?,
        &format!("{} (embedded config)", path.display()),
    )
}

/// Loads a checkpoint: rebuilds the model's store from the embedded config and fills every entry; missing or
/// mis-shaped tensors are errors naming the file.
pub fn load<T: Float>(path: &Path) -> Result<Checkpoint<T>> {
    let (arrays, meta) = read_safetensors(path)?;
    let format = meta_field(&meta, path, "format")?;
    if format != FORMAT {
        return Err(Error::at(
            path,
            format!("checkpoint format '{format}' is not {FORMAT}"),
        ));
    }
    let config = Config::from_toml(
        meta_field(&meta, path, "config")?,
        &format!("{} (embedded config)", path.display()),
    )?;
    let step: u64 = parse_meta(&meta, path, "step")?;
    let epoch: usize = parse_meta(&meta, path, "epoch")?;
    let seed: u64 = parse_meta(&meta, path, "seed")?;
    let data_rng: RngState = serde_json::from_str(meta_field(&meta, path, "data_rng")?)
        .map_err(|e| Error::at(path, format!("checkpoint metadata 'data_rng': {e}")))?;
    let dtype = meta_field(&meta, path, "dtype")?.to_string();
    let (_, mut store) = crate::model::detector::Detector::new::<T>(&config, 0);
    let by_name: HashMap<&str, &NamedArray> = arrays.iter().map(|a| (a.name.as_str(), a)).collect();
    let names: Vec<(String, Vec<usize>)> = store
        .entries()
        .iter()
        .map(|e| (e.name.clone(), e.value.shape().to_vec()))
        .collect();
    let mut missing = Vec::new();
    for (name, shape) in &names {
        match by_name.get(name.as_str()) {
            Some(a) if &a.shape == shape => store.set(name, Tensor::from_f64s(&a.data, shape))?,
            Some(a) => {
                return Err(Error::at(
                    path,
                    format!(
                        "{name}: shape {:?} in the file, {:?} in the model",
                        a.shape, shape
                    ),
                ));
            }
            None => missing.push(name.as_str()),
        }
    }
    if !missing.is_empty() {
        return Err(Error::at(
            path,
            format!(
                "checkpoint lacks {} tensors of its own config: {}",
                missing.len(),
                missing.join(", ")
            ),
        ));
    }
    let mut moments = HashMap::new();
    for a in &arrays {
        if let Some(name) = a.name.strip_prefix(M_PREFIX) {
            let v = by_name
                .get(format!("{V_PREFIX}{name}").as_str())
                .ok_or_else(|| Error::at(path, format!("{name}: exp_avg without exp_avg_sq")))?;
            let conv = |d: &[f64]| d.iter().map(|&x| T::from_f64(x)).collect::<Vec<T>>();
            moments.insert(name.to_string(), (conv(&a.data), conv(&v.data)));
        }
    }
    Ok(Checkpoint {
        config,
        store,
        moments,
        state: RunState {
            step,
            epoch,
            seed,
            data_rng,
        },
        dtype,
    })
}

impl<T: Float> Checkpoint<T> {
    /// The optimiser restored from the checkpoint (moments of every trainable parameter must be present).
    pub fn optimizer(&self, cfg: AdamWConfig, path: &Path) -> Result<AdamW<T>> {
        let mut opt = AdamW::new(cfg, &self.store);
        for mo in &mut opt.moments {
            let (m, v) = self
                .moments
                .get(&mo.name)
                .ok_or_else(|| Error::at(path, format!("no optimiser moments for {}", mo.name)))?;
            *mo = Moments {
                name: mo.name.clone(),
                m: m.clone(),
                v: v.clone(),
            };
        }
        opt.step = self.state.step;
        Ok(opt)
    }
}

/// The checkpoint file name of a step.
pub fn file_name(step: u64) -> String {
    format!("step-{step:07}.safetensors")
}

/// Finished checkpoints in `dir`, oldest first (temporary files of interrupted writes are ignored).
pub fn list(dir: &Path) -> Vec<(u64, PathBuf)> {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut v: Vec<(u64, PathBuf)> = rd
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file())
        .filter_map(|p| {
            let n = p.file_name()?.to_str()?;
            let step = n
                .strip_prefix("step-")?
                .strip_suffix(".safetensors")?
                .parse()
                .ok()?;
            Some((step, p))
        })
        .collect();
    v.sort();
    v
}

/// Deletes all but the newest `keep` checkpoints in `dir`.
pub fn prune(dir: &Path, keep: usize) -> Result<()> {
    let all = list(dir);
    for (_, p) in all.iter().take(all.len().saturating_sub(keep)) {
        std::fs::remove_file(p).map_err(|e| Error::at(p, format!("cannot delete: {e}")))?;
    }
    Ok(())
}
