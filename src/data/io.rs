//! File helpers with errors that name the file: images, depth PNGs, `.npy` arrays, whitespace matrices,
//! and atomic writes.

use std::io::Write;
use std::path::Path;

use nalgebra::Matrix4;

use crate::error::{Context, Error, Result};

/// Decodes an RGB image (JPEG or PNG).
pub fn read_rgb(path: &Path) -> Result<image::RgbImage> {
    if !path.exists() {
        return Err(Error::at(path, "file not found"));
    }
    let img = image::ImageReader::open(path)
        .at(path)?
        .with_guessed_format()
        .at(path)?
        .decode()
        .map_err(|e| Error::at(path, format!("cannot decode image: {e}")))?;
    Ok(img.to_rgb8())
}

/// A depth map in metres (0 where unknown).
#[derive(Clone, Debug, PartialEq)]
pub struct DepthMap {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// Row-major depths in metres.
    pub data: Vec<f32>,
}

impl DepthMap {
    /// Depth at integer pixel (x, y).
    pub fn at(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.width + x]
    }
}

/// Decodes a 16-bit depth PNG into metres (value / `scale`; 0 stays 0 = unknown).
pub fn read_depth_png(path: &Path, scale: f64) -> Result<DepthMap> {
    if !path.exists() {
        return Err(Error::at(path, "depth file not found"));
    }
    let img = image::ImageReader::open(path)
        .at(path)?
        .with_guessed_format()
        .at(path)?
        .decode()
        .map_err(|e| Error::at(path, format!("cannot decode depth image: {e}")))?;
    let l = match img {
        image::DynamicImage::ImageLuma16(l) => l,
        other => {
            return Err(Error::at(
                path,
                format!(
                    "depth must be a 16-bit single-channel PNG, found {:?}",
                    other.color()
                ),
            ));
        }
    };
    let (w, h) = l.dimensions();
    Ok(DepthMap {
        width: w as usize,
        height: h as usize,
        data: l
            .into_raw()
            .into_iter()
            .map(|v| (v as f64 / scale) as f32)
            .collect(),
    })
}

/// Encodes metres as a 16-bit PNG (value = round(depth · scale), clamped to u16).
pub fn encode_depth_png(d: &DepthMap, scale: f64) -> Vec<u8> {
    let raw: Vec<u16> = d
        .data
        .iter()
        .map(|&v| (v as f64 * scale).round().clamp(0.0, 65535.0) as u16)
        .collect();
    let img = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(
        d.width as u32,
        d.height as u32,
        raw,
    )
    .expect("depth size");
    let mut out = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
        .expect("png encode to memory");
    out
}

/// Encodes an RGB image as PNG bytes.
pub fn encode_png(img: &image::RgbImage) -> Vec<u8> {
    let mut out = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
        .expect("png encode to memory");
    out
}

/// Encodes an RGB image as JPEG bytes at the given quality.
pub fn encode_jpeg(img: &image::RgbImage, quality: u8) -> Vec<u8> {
    let mut out = Vec::new();
    let mut enc = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, quality);
    enc.encode_image(img).expect("jpeg encode to memory");
    out
}

/// Reads a whitespace-separated 4x4 matrix (ScanNet pose / intrinsic text files).
pub fn read_matrix4_txt(path: &Path) -> Result<Matrix4<f64>> {
    let s =
        std::fs::read_to_string(path).map_err(|e| Error::at(path, format!("cannot read: {e}")))?;
    let vals: Vec<f64> = s
        .split_whitespace()
        .map(|t| {
            t.parse::<f64>()
                .map_err(|_| Error::at(path, format!("'{t}' is not a number")))
        })
        .collect::<Result<_>>()?;
    if vals.len() != 16 {
        return Err(Error::at(
            path,
            format!(
                "expected a 4x4 matrix (16 numbers), found {} numbers",
                vals.len()
            ),
        ));
    }
    Ok(Matrix4::from_row_slice(&vals))
}

/// Formats a 4x4 matrix as 4 lines of 4 numbers (shortest round-trip decimal).
pub fn format_matrix4(m: &Matrix4<f64>) -> String {
    let mut s = String::new();
    for r in 0..4 {
        let row: Vec<String> = (0..4).map(|c| format!("{}", m[(r, c)])).collect();
        s.push_str(&row.join(" "));
        s.push('\n');
    }
    s
}

/// A float array read from `.npy`: shape and row-major values (f32 and f64 files are accepted).
pub fn read_npy_f64(path: &Path) -> Result<(Vec<usize>, Vec<f64>)> {
    let bytes = std::fs::read(path).map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            Error::at(path, "file not found")
        } else {
            Error::at(path, format!("cannot read: {e}"))
        }
    })?;
    let npy = npyz::NpyFile::new(&bytes[..])
        .map_err(|e| Error::at(path, format!("not a valid .npy file: {e}")))?;
    let shape: Vec<usize> = npy.shape().iter().map(|&d| d as usize).collect();
    let n: usize = shape.iter().product();
    if npy.order() == npyz::Order::Fortran && shape.len() > 1 {
        return Err(Error::at(
            path,
            "Fortran-order .npy arrays are not supported",
        ));
    }
    let descr = npy.dtype().descr();
    let vals: Vec<f64> = match descr.as_str() {
        "'<f8'" => npy
            .into_vec::<f64>()
            .map_err(|e| Error::at(path, format!("truncated or corrupt .npy data: {e}")))?,
        "'<f4'" => npy
            .into_vec::<f32>()
            .map_err(|e| Error::at(path, format!("truncated or corrupt .npy data: {e}")))?
            .into_iter()
            .map(f64::from)
            .collect(),
        "'<i8'" => npy
            .into_vec::<i64>()
            .map_err(|e| Error::at(path, format!("truncated or corrupt .npy data: {e}")))?
            .into_iter()
            .map(|v| v as f64)
            .collect(),
        other => {
            return Err(Error::at(
                path,
                format!("unsupported .npy dtype {other} (expected float32 or float64)"),
            ));
        }
    };
    if vals.len() != n {
        return Err(Error::at(
            path,
            format!(
                "truncated .npy: shape {shape:?} needs {n} values, found {}",
                vals.len()
            ),
        ));
    }
    Ok((shape, vals))
}

/// Encodes a float64 array as `.npy` (format 1.0, C order).
pub fn encode_npy_f64(shape: &[usize], vals: &[f64]) -> Vec<u8> {
    assert_eq!(vals.len(), shape.iter().product::<usize>());
    let shape_s = match shape.len() {
        1 => format!("({},)", shape[0]),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(|d| d.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    let mut header = format!("{{'descr': '<f8', 'fortran_order': False, 'shape': {shape_s}, }}");
    let total = 10 + header.len() + 1;
    header.push_str(&" ".repeat((64 - total % 64) % 64));
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in vals {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

/// Writes a file atomically: to a temporary sibling, then renamed over the target, so a reader never sees a
/// half-written file. When any step fails (a full disk, a target that cannot be replaced), the temporary file
/// is removed and the target is left as it was.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)
            .map_err(|e| Error::at(dir, format!("cannot create directory: {e}")))?;
    }
    let tmp = path.with_extension(format!(
        "{}.tmp",
        path.extension().and_then(|e| e.to_str()).unwrap_or("")
    ));
    let written = (|| {
        let mut f = std::fs::File::create(&tmp)
            .map_err(|e| Error::at(&tmp, format!("cannot create: {e}")))?;
        f.write_all(bytes)
            .map_err(|e| Error::at(&tmp, format!("cannot write: {e}")))?;
        f.sync_all()
            .map_err(|e| Error::at(&tmp, format!("cannot sync: {e}")))?;
        drop(f);
        std::fs::rename(&tmp, path)
            .map_err(|e| Error::at(path, format!("cannot rename into place: {e}")))
    })();
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    written
}
