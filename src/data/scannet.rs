//! ScanNet reader for the layout of docs/reference.md, "ScanNet layout": `posed_images/<scene>/NNNNN.{jpg,png,txt}`
//! with
//! `intrinsic.txt`, `scannet_instance_data/<scene>_aligned_bbox.npy` and `<scene>_axis_align_matrix.npy`,
//! and `meta_data/scannetv2_{train,val}.txt`.
//!
//! Conventions (docs/reference.md, "ScanNet frames and boxes"): pose files are camera-to-raw-world; the axis-align
//! matrix A maps raw to
//! aligned world, so the camera-to-world pose in the scene frame is A·T. Boxes in `_aligned_bbox.npy` are
//! already in the aligned frame: (cx, cy, cz, dx, dy, dz, nyu40id); ids outside the 18 classes are dropped.
//! Frames are the sorted `.txt` poses (without `intrinsic.txt`) zipped with the sorted `.jpg` images; a frame
//! whose pose has a non-finite entry is skipped with a warning.

use std::path::{Path, PathBuf};

use nalgebra::Matrix4;

use crate::data::classes::{SCANNET_CLASSES, scannet_label_of_nyu40};
use crate::data::io::{read_matrix4_txt, read_npy_f64};
use crate::data::scene::{Frame, GtBox, Layout, Scene};
use crate::error::{Error, Result};
use crate::geometry::Camera;

/// Checks that a 4x4 matrix is finite with an invertible top-left 3x3.
pub(crate) fn check_invertible(m: &Matrix4<f64>, path: &Path, what: &str) -> Result<()> {
    let r = m.fixed_view::<3, 3>(0, 0).into_owned();
    let det = r.determinant();
    if !det.is_finite() || det.abs() < 1e-9 {
        return Err(Error::at(
            path,
            format!("{what} is singular (determinant {det:.3e}); it cannot be inverted"),
        ));
    }
    Ok(())
}

/// Validates a 4x4 intrinsic: finite, fx, fy > 0, invertible.
pub(crate) fn check_intrinsic(k: &Matrix4<f64>, path: &Path) -> Result<()> {
    if k.iter().any(|v| !v.is_finite()) {
        return Err(Error::at(path, "intrinsic has a non-finite entry"));
    }
    if k[(0, 0)] <= 0.0 || k[(1, 1)] <= 0.0 {
        return Err(Error::at(
            path,
            format!(
                "intrinsic does not invert: fx = {}, fy = {} must be positive",
                k[(0, 0)],
                k[(1, 1)]
            ),
        ));
    }
    check_invertible(k, path, "intrinsic")
}

/// Reads a split list (`meta_data/scannetv2_<split>.txt`): one scene id per line.
pub fn read_split(root: &Path, split: &str) -> Result<Vec<String>> {
    let p = root
        .join("meta_data")
        .join(format!("scannetv2_{split}.txt"));
    let s = std::fs::read_to_string(&p)
        .map_err(|e| Error::at(&p, format!("cannot read split list: {e}")))?;
    Ok(s.lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .map(String::from)
        .collect())
}

fn sorted_files(dir: &Path, ext: &str, skip: &str) -> Result<Vec<PathBuf>> {
    let rd = std::fs::read_dir(dir)
        .map_err(|e| Error::at(dir, format!("cannot list directory: {e}")))?;
    let mut v: Vec<PathBuf> = rd
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension().and_then(|e| e.to_str()) == Some(ext)
                && p.file_name().and_then(|n| n.to_str()) != Some(skip)
        })
        .collect();
    v.sort();
    Ok(v)
}

/// Reads the boxes of `<scene>_aligned_bbox.npy`, dropping nyu40 ids outside the 18 classes.
pub fn read_boxes(path: &Path, warnings: &mut Vec<String>) -> Result<Vec<GtBox>> {
    let (shape, v) = read_npy_f64(path)?;
    if shape.len() != 2 || (shape[1] != 7 && shape[0] != 0) {
        return Err(Error::at(
            path,
            format!(
                "expected a (K, 7) box array (cx, cy, cz, dx, dy, dz, nyu40id), found shape {shape:?}"
            ),
        ));
    }
    let mut boxes = Vec::new();
    let mut dropped = 0;
    for (i, r) in v.chunks(7).enumerate() {
        if r.iter().any(|x| !x.is_finite()) {
            return Err(Error::at(path, format!("box {i} has a non-finite value")));
        }
        if r[3] <= 0.0 || r[4] <= 0.0 || r[5] <= 0.0 {
            return Err(Error::at(
                path,
                format!(
                    "box {i} has a non-positive size ({}, {}, {})",
                    r[3], r[4], r[5]
                ),
            ));
        }
        let id = r[6];
        if id.fract() != 0.0 || !(0.0..=40.0).contains(&id) {
            return Err(Error::at(
                path,
                format!("box {i} has label {id}, which is not a nyu40 id (an integer in 0..=40)"),
            ));
        }
        match scannet_label_of_nyu40(id as u32) {
            Some(label) => boxes.push(GtBox {
                center: [r[0], r[1], r[2]],
                size: [r[3], r[4], r[5]],
                label,
            }),
            None => dropped += 1,
        }
    }
    if dropped > 0 {
        warnings.push(format!(
            "{}: dropped {dropped} boxes whose nyu40 id is not one of the 18 classes",
            path.display()
        ));
    }
    Ok(boxes)
}

/// Reads one ScanNet scene.
pub fn read_scene(root: &Path, scene: &str) -> Result<Scene> {
    if !root.is_dir() {
        return Err(Error::at(root, "data directory not found"));
    }
    let dir = root.join("posed_images").join(scene);
    if !dir.is_dir() {
        return Err(Error::at(
            &dir,
            format!("scene '{scene}' has no posed_images directory"),
        ));
    }
    let inst = root.join("scannet_instance_data");
    let kpath = dir.join("intrinsic.txt");
    if !kpath.exists() {
        return Err(Error::at(&kpath, "intrinsic file not found"));
    }
    let k = read_matrix4_txt(&kpath)?;
    check_intrinsic(&k, &kpath)?;
    let apath = inst.join(format!("{scene}_axis_align_matrix.npy"));
    let (ashape, av) = read_npy_f64(&apath)?;
    if ashape.iter().product::<usize>() != 16 {
        return Err(Error::at(
            &apath,
            format!("expected a 4x4 matrix, found shape {ashape:?}"),
        ));
    }
    let a = Matrix4::from_row_slice(&av);
    if a.iter().any(|v| !v.is_finite()) {
        return Err(Error::at(
            &apath,
            "axis-align matrix has a non-finite entry",
        ));
    }
    check_invertible(&a, &apath, "axis-align matrix")?;
    let mut warnings = Vec::new();
    let boxes = read_boxes(
        &inst.join(format!("{scene}_aligned_bbox.npy")),
        &mut warnings,
    )?;

    let poses = sorted_files(&dir, "txt", "intrinsic.txt")?;
    let images = sorted_files(&dir, "jpg", "")?;
    if poses.len() != images.len() {
        return Err(Error::at(
            &dir,
            format!(
                "mismatched frame counts: {} pose files but {} colour images",
                poses.len(),
                images.len()
            ),
        ));
    }
    if poses.is_empty() {
        return Err(Error::at(
            &dir,
            "empty scene: no frames (NNNNN.jpg + NNNNN.txt)",
        ));
    }
    let mut frames = Vec::with_capacity(poses.len());
    for (pp, ip) in poses.iter().zip(&images) {
        let t = read_matrix4_txt(pp)?;
        if t.iter().any(|v| !v.is_finite()) {
            warnings.push(format!(
                "{}: skipped frame with a non-finite pose",
                pp.display()
            ));
            continue;
        }
        check_invertible(&t, pp, "pose")?;
        let name = ip.file_stem().unwrap().to_string_lossy().to_string();
        let depth = ip.with_extension("png");
        frames.push(Frame {
            name,
            rgb_path: ip.clone(),
            depth_path: depth.exists().then_some(depth),
            depth_scale: 1000.0,
            camera: Camera {
                intrinsic: k,
                cam_to_world: a * t,
            },
        });
    }
    if frames.is_empty() {
        return Err(Error::at(&dir, "empty scene: every frame was skipped"));
    }
    Ok(Scene {
        name: scene.to_string(),
        layout: Layout::Scannet,
        frames,
        boxes,
        classes: SCANNET_CLASSES.iter().map(|s| s.to_string()).collect(),
        axis_align: a,
        warnings,
    })
}
