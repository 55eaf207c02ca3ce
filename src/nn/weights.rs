//! Named tensors in safetensors files: reading (f32, f64, f16, bf16) and atomic writing, and loading a file
//! into a [`ParamStore`] under a prefix with a clear report of missing, unexpected and mis-shaped tensors.

use std::collections::HashMap;
use std::path::Path;

use safetensors::{Dtype, SafeTensors};

use super::ParamStore;
use crate::error::{Error, Result};
use crate::tensor::{Float, Tensor};

/// A named tensor read from a file (values widened to f64).
#[derive(Clone, Debug)]
pub struct NamedArray {
    /// Name.
    pub name: String,
    /// Shape.
    pub shape: Vec<usize>,
    /// Values.
    pub data: Vec<f64>,
}

fn f16_to_f64(b: u16) -> f64 {
    let s = if b >> 15 == 1 { -1.0 } else { 1.0 };
    let e = ((b >> 10) & 0x1f) as i32;
    let m = (b & 0x3ff) as f64;
    match e {
        0 => s * m * 2f64.powi(-24),
        31 => {
            if m == 0.0 {
                s * f64::INFINITY
            } else {
                f64::NAN
            }
        }
        _ => s * (1.0 + m / 1024.0) * 2f64.powi(e - 15),
    }
}

/// The `__metadata__` of a safetensors file, reading its header only (the tensors are not read).
pub fn read_metadata(path: &Path) -> Result<HashMap<String, String>> {
    use std::io::Read;
    let bad = |e: String| Error::at(path, format!("not a valid safetensors file: {e}"));
    let mut f =
        std::fs::File::open(path).map_err(|e| Error::at(path, format!("cannot read: {e}")))?;
    let mut len = [0u8; 8];
    f.read_exact(&mut len).map_err(|e| bad(e.to_string()))?;
    let n = u64::from_le_bytes(len);
    if n > 100_000_000 {
        return Err(bad(format!("a header of {n} bytes")));
    }
    let mut header = vec![0u8; n as usize];
    f.read_exact(&mut header).map_err(|e| bad(e.to_string()))?;
    let json: serde_json::Value =
        serde_json::from_slice(&header).map_err(|e| bad(e.to_string()))?;
    Ok(json
        .get("__metadata__")
        .and_then(|m| m.as_object())
        .map(|m| {
            m.iter()
                .filter_map(|(k, v)| Some((k.clone(), v.as_str()?.to_string())))
                .collect()
        })
        .unwrap_or_default())
}

/// Reads every tensor of a safetensors file.
pub fn read_safetensors(path: &Path) -> Result<(Vec<NamedArray>, HashMap<String, String>)> {
    let bytes = std::fs::read(path).map_err(|e| Error::at(path, format!("cannot read: {e}")))?;
    let st = SafeTensors::deserialize(&bytes)
        .map_err(|e| Error::at(path, format!("not a valid safetensors file: {e}")))?;
    let (_, meta) = SafeTensors::read_metadata(&bytes)
        .map_err(|e| Error::at(path, format!("not a valid safetensors file: {e}")))?;
    let metadata = meta.metadata().clone().unwrap_or_default();
    let mut out = Vec::new();
    let mut names: Vec<String> = st.names().into_iter().map(String::from).collect();
    names.sort();
    for name in names {
        let t = st
            .tensor(&name)
            .map_err(|e| Error::at(path, format!("{name}: {e}")))?;
        let d = t.data();
        let data: Vec<f64> = match t.dtype() {
            Dtype::F32 => d
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()) as f64)
                .collect(),
            Dtype::F64 => d
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
                .collect(),
            Dtype::BF16 => d
                .chunks_exact(2)
                .map(|c| f32::from_bits((u16::from_le_bytes([c[0], c[1]]) as u32) << 16) as f64)
                .collect(),
            Dtype::F16 => d
                .chunks_exact(2)
                .map(|c| f16_to_f64(u16::from_le_bytes([c[0], c[1]])))
                .collect(),
            Dtype::I64 => d
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().unwrap()) as f64)
                .collect(),
            other => {
                return Err(Error::at(
                    path,
                    format!(
                        "{name}: unsupported dtype {other:?} (expected f32, f64, f16, bf16 or i64)"
                    ),
                ));
            }
        };
        out.push(NamedArray {
            name,
            shape: t.shape().to_vec(),
            data,
        });
    }
    Ok((out, metadata))
}

/// Element type written to a file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FileDtype {
    /// 32-bit float.
    F32,
    /// 64-bit float.
    F64,
}

/// Serialises named tensors to safetensors bytes (in name order), with string metadata.
pub fn encode_safetensors(
    tensors: &[NamedArray],
    dtype: FileDtype,
    metadata: &HashMap<String, String>,
) -> Result<Vec<u8>> {
    let bufs: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|t| {
            let b: Vec<u8> = match dtype {
                FileDtype::F32 => t
                    .data
                    .iter()
                    .flat_map(|&v| (v as f32).to_le_bytes())
                    .collect(),
                FileDtype::F64 => t.data.iter().flat_map(|&v| v.to_le_bytes()).collect(),
            };
            (t.name.clone(), t.shape.clone(), b)
        })
        .collect();
    let dt = match dtype {
        FileDtype::F32 => Dtype::F32,
        FileDtype::F64 => Dtype::F64,
    };
    let views: Vec<(String, safetensors::tensor::TensorView)> = bufs
        .iter()
        .map(|(n, s, b)| {
            (
                n.clone(),
                safetensors::tensor::TensorView::new(dt, s.clone(), b).expect("tensor view"),
            )
        })
        .collect();
    safetensors::serialize(views, Some(metadata.clone()))
        .map_err(|e| Error::msg(format!("cannot serialise tensors: {e}")))
}

/// Loads tensors named without `prefix` (e.g. torchvision names for `prefix = "backbone."`) into every store
/// entry under that prefix. Names matching `ignore` prefixes (e.g. `fc.`) are skipped. Missing, unexpected and
/// mis-shaped tensors are all reported in one error naming the file.
pub fn load_prefixed<T: Float>(
    store: &mut ParamStore<T>,
    path: &Path,
    prefix: &str,
    ignore: &[&str],
) -> Result<usize> {
    let (arrays, _) = read_safetensors(path)?;
    let expected: Vec<(String, Vec<usize>)> = store
        .entries()
        .iter()
        .filter(|e| e.name.starts_with(prefix))
        .map(|e| (e.name[prefix.len()..].to_string(), e.value.shape().to_vec()))
        .collect();
    let exp_map: HashMap<&str, &Vec<usize>> =
        expected.iter().map(|(n, s)| (n.as_str(), s)).collect();
    let file_map: HashMap<&str, &NamedArray> =
        arrays.iter().map(|a| (a.name.as_str(), a)).collect();
    let mut missing: Vec<&str> = expected
        .iter()
        .map(|(n, _)| n.as_str())
        .filter(|n| !file_map.contains_key(n))
        .collect();
    let mut unexpected: Vec<&str> = arrays
        .iter()
        .map(|a| a.name.as_str())
        .filter(|n| !exp_map.contains_key(n) && !ignore.iter().any(|i| n.starts_with(i)))
        .collect();
    let mut misshaped: Vec<String> = Vec::new();
    for a in &arrays {
        if let Some(s) = exp_map.get(a.name.as_str()) {
            // 0-d buffers may be stored as shape [] or [1]
            let same = **s == a.shape || (s.is_empty() && a.shape.iter().product::<usize>() == 1);
            if !same {
                misshaped.push(format!("{} (file {:?}, model {:?})", a.name, a.shape, s));
            }
        }
    }
    // num_batches_tracked is optional in files
    missing.retain(|n| !n.ends_with("num_batches_tracked"));
    missing.sort_unstable();
    unexpected.sort_unstable();
    if !missing.is_empty() || !unexpected.is_empty() || !misshaped.is_empty() {
        let mut msg = String::from("weights do not match the model:");
        if !missing.is_empty() {
            msg.push_str(&format!(
                "\n  missing ({}): {}",
                missing.len(),
                missing.join(", ")
            ));
        }
        if !unexpected.is_empty() {
            msg.push_str(&format!(
                "\n  unexpected ({}): {}",
                unexpected.len(),
                unexpected.join(", ")
            ));
        }
        if !misshaped.is_empty() {
            msg.push_str(&format!(
                "\n  mis-shaped ({}): {}",
                misshaped.len(),
                misshaped.join(", ")
            ));
        }
        return Err(Error::at(path, msg));
    }
    let mut n = 0;
    for (name, shape) in &expected {
        if let Some(a) = file_map.get(name.as_str()) {
            store.set(
                &format!("{prefix}{name}"),
                Tensor::from_f64s(&a.data, shape),
            )?;
            n += 1;
        }
    }
    Ok(n)
}

/// What [`load_by_name`] did: how many store entries were filled, which start from their seeded initialisation
/// because the file lacks them, and which tensors of the file the model has no use for.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct InitReport {
    /// The file.
    pub path: String,
    /// Entries (parameters and buffers) loaded from the file.
    pub loaded: usize,
    /// Entries the file lacks (they keep their seeded initialisation).
    pub missing: Vec<String>,
    /// Tensors of the file that are not in the model (optimiser moments are not counted).
    pub unused: Vec<String>,
    /// Entries the file has with another shape, "name (file [..], model [..])" (only [`load_matching`]
    /// keeps going past them; they keep their seeded initialisation).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub misshaped: Vec<String>,
}

/// Loads every store entry whose name is in the safetensors file at `path` (a go-n3rdet checkpoint or an
/// export under our names), for `train --init`. Entries the file lacks keep their value and are listed in the
/// report; a tensor of another shape, or a file that matches no entry at all, is an error naming the file.
pub fn load_by_name<T: Float>(store: &mut ParamStore<T>, path: &Path) -> Result<InitReport> {
    let report = fill_matching(store, path)?;
    if !report.misshaped.is_empty() {
        return Err(Error::at(
            path,
            format!(
                "--init: {} tensors have another shape than the model's: {}",
                report.misshaped.len(),
                report.misshaped.join(", ")
            ),
        ));
    }
    matched_some(report, path, "--init: ")
}

/// [`load_by_name`] where a tensor of another shape is not an error but keeps the entry's value (listed in
/// the report's `misshaped`): for `trace --checkpoint` with a row that changes a layer's shape. A file that
/// matches no entry at all is still an error.
pub fn load_matching<T: Float>(store: &mut ParamStore<T>, path: &Path) -> Result<InitReport> {
    let report = fill_matching(store, path)?;
    matched_some(report, path, "")
}

/// The report, or an error naming the file (after `who`) when it filled no entry.
fn matched_some(report: InitReport, path: &Path, who: &str) -> Result<InitReport> {
    if report.loaded == 0 {
        return Err(Error::at(
            path,
            format!(
                "{who}no tensor of this file has a name of the model (expected go-n3rdet names such \
                 as backbone.conv1.weight)"
            ),
        ));
    }
    Ok(report)
}

/// Fills every store entry that the file at `path` has under its name with its shape, and reports the rest.
fn fill_matching<T: Float>(store: &mut ParamStore<T>, path: &Path) -> Result<InitReport> {
    let (arrays, _) = read_safetensors(path)?;
    let file_map: HashMap<&str, &NamedArray> =
        arrays.iter().map(|a| (a.name.as_str(), a)).collect();
    let entries: Vec<(String, Vec<usize>)> = store
        .entries()
        .iter()
        .map(|e| (e.name.clone(), e.value.shape().to_vec()))
        .collect();
    let mut report = InitReport {
        path: path.display().to_string(),
        ..InitReport::default()
    };
    for (name, shape) in &entries {
        match file_map.get(name.as_str()) {
            Some(a) if a.shape == *shape || (shape.is_empty() && a.data.len() == 1) => {
                store.set(name, Tensor::from_f64s(&a.data, shape))?;
                report.loaded += 1;
            }
            Some(a) => report
                .misshaped
                .push(format!("{name} (file {:?}, model {shape:?})", a.shape)),
            None => report.missing.push(name.clone()),
        }
    }
    let known: std::collections::HashSet<&str> = entries.iter().map(|(n, _)| n.as_str()).collect();
    report.unused = arrays
        .iter()
        .map(|a| a.name.clone())
        .filter(|n| !known.contains(n.as_str()) && !n.starts_with("optimizer."))
        .collect();
    Ok(report)
}
