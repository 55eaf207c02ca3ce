//! ARKitScenes reader for the raw 3DOD layout:
//!
//! ```text
//! <root>/[Training|Validation/]<scene>/<scene>_frames/lowres_wide/<scene>_<ts>.png
//!                                   .../lowres_depth/<scene>_<ts>.png              (uint16, millimetres)
//!                                   .../lowres_wide_intrinsics/<scene>_<ts>.pincam (w h fx fy cx cy)
//!                                   .../lowres_wide.traj                           (ts rx ry rz tx ty tz)
//! <root>/.../<scene>/<scene>_3dod_annotation.json
//! <root>/.../<scene>/<scene>_axis_align_matrix.npy   (optional, go-n3rdet's addition)
//! ```
//!
//! Conventions (docs/reference.md, "ARKitScenes"): frame ids are the timestamps in the depth file names, sorted as
//! strings; a
//! frame's intrinsic is the `.pincam` of the same timestamp, else of the timestamp ∓ 0.001; its pose is the
//! trajectory entry whose timestamp rounds to the same 3 decimals, else any entry within 0.005 s. A trajectory
//! line holds a world-to-camera rotation (axis-angle) and translation; it is inverted to camera-to-world. Frames
//! with non-finite poses are skipped with a warning. Annotation boxes are oriented: `normalizedAxes` is a
//! row-major 3x3 whose rows are the box axes in world coordinates (ARKitScenes' `compute_box_3d` rotates the
//! local corners by its transpose), `axesLengths` the full lengths along them. Each becomes the axis-aligned box
//! of its extent: centre = centroid, size_a = Σ_j |R_ja| · len_j. When `<scene>_axis_align_matrix.npy` exists
//! (raw → aligned, as in ScanNet), it is applied to poses and boxes before taking the extent.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Matrix4, Vector3};

use crate::data::classes::{ARKIT_CLASSES, arkit_label};
use crate::data::io::read_npy_f64;
use crate::data::scannet::{check_intrinsic, check_invertible};
use crate::data::scene::{Frame, GtBox, Layout, Scene};
use crate::error::{Error, Result};
use crate::geometry::Camera;
use crate::geometry::camera::{axis_angle_to_matrix, rigid_inverse};

/// Finds a scene directory under `root`, `root/Training` or `root/Validation`.
pub fn scene_dir(root: &Path, scene: &str) -> Result<PathBuf> {
    if !root.is_dir() {
        return Err(Error::at(root, "data directory not found"));
    }
    for sub in ["", "Training", "Validation"] {
        let d = root.join(sub).join(scene);
        if d.is_dir() {
            return Ok(d);
        }
    }
    Err(Error::at(
        root,
        format!("scene '{scene}' not found (looked in ., Training/ and Validation/)"),
    ))
}

/// Scene ids of a split folder (`Training` or `Validation`), sorted.
pub fn list_split(root: &Path, split_dir: &str) -> Result<Vec<String>> {
    let d = root.join(split_dir);
    let rd = std::fs::read_dir(&d)
        .map_err(|e| Error::at(&d, format!("cannot list split directory: {e}")))?;
    let mut v: Vec<String> = rd
        .filter_map(|e| e.ok())
        .filter(|e| e.path().is_dir())
        .map(|e| e.file_name().to_string_lossy().to_string())
        .collect();
    v.sort();
    Ok(v)
}

fn parse_numbers(path: &Path, line: &str, n: usize, lineno: usize) -> Result<Vec<f64>> {
    let v: Vec<f64> = line
        .split_whitespace()
        .map(|t| {
            t.parse::<f64>()
                .map_err(|_| Error::at(path, format!("line {lineno}: '{t}' is not a number")))
        })
        .collect::<Result<_>>()?;
    if v.len() != n {
        return Err(Error::at(
            path,
            format!("line {lineno}: expected {n} numbers, found {}", v.len()),
        ));
    }
    Ok(v)
}

/// Key of a timestamp rounded to 3 decimals (in milliseconds).
fn ts_key(ts: f64) -> i64 {
    (ts * 1000.0).round() as i64
}

/// Reads one ARKitScenes scene.
#[allow(clippy::too_many_lines)] // the ARKitScenes reader: each file of the layout in turn, every error naming its file (docs/architecture.md, "Long functions")
pub fn read_scene(root: &Path, scene: &str) -> Result<Scene> {
    let dir = scene_dir(root, scene)?;
    let fdir = dir.join(format!("{scene}_frames"));
    if !fdir.is_dir() {
        return Err(Error::at(&fdir, "frames directory not found"));
    }
    let mut warnings = Vec::new();
    // alignment (optional)
    let apath = dir.join(format!("{scene}_axis_align_matrix.npy"));
    let a = if apath.exists() {
        let (s, v) = read_npy_f64(&apath)?;
        if s.iter().product::<usize>() != 16 {
            return Err(Error::at(
                &apath,
                format!("expected a 4x4 matrix, found shape {s:?}"),
            ));
        }
        let a = Matrix4::from_row_slice(&v);
        check_invertible(&a, &apath, "axis-align matrix")?;
        a
    } else {
        Matrix4::identity()
    };
    // trajectory
    let tpath = fdir.join("lowres_wide.traj");
    let traj_s = std::fs::read_to_string(&tpath)
        .map_err(|e| Error::at(&tpath, format!("cannot read trajectory: {e}")))?;
    let mut traj: BTreeMap<i64, (f64, Matrix4<f64>)> = BTreeMap::new();
    for (i, line) in traj_s
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
    {
        let v = parse_numbers(&tpath, line, 7, i + 1)?;
        let r = axis_angle_to_matrix(Vector3::new(v[1], v[2], v[3]));
        let mut w2c = Matrix4::identity();
        w2c.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
        w2c[(0, 3)] = v[4];
        w2c[(1, 3)] = v[5];
        w2c[(2, 3)] = v[6];
        let c2w = if w2c.iter().all(|x| x.is_finite()) {
            rigid_inverse(&w2c)
        } else {
            w2c
        };
        traj.insert(ts_key(v[0]), (v[0], c2w));
    }
    // frames from the depth file names
    let ddir = fdir.join("lowres_depth");
    let rd = std::fs::read_dir(&ddir)
        .map_err(|e| Error::at(&ddir, format!("cannot list depth frames: {e}")))?;
    let mut ids: Vec<String> = rd
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let n = e.file_name().to_string_lossy().to_string();
            n.strip_suffix(".png")
                .and_then(|s| s.split('_').nth(1))
                .map(String::from)
        })
        .collect();
    ids.sort();
    if ids.is_empty() {
        return Err(Error::at(
            &ddir,
            "empty scene: no depth frames <scene>_<timestamp>.png",
        ));
    }
    let idir = fdir.join("lowres_wide_intrinsics");
    let rgbdir = fdir.join("lowres_wide");
    let mut frames = Vec::new();
    for id in ids {
        let ts: f64 = id
            .parse()
            .map_err(|_| Error::at(&ddir, format!("frame id '{id}' is not a timestamp")))?;
        let kp = [ts, ts - 0.001, ts + 0.001]
            .iter()
            .map(|t| idir.join(format!("{scene}_{t:.3}.pincam")))
            .find(|p| p.exists())
            .ok_or_else(|| {
                Error::at(
                    &idir,
                    format!(
                        "no intrinsics for frame {id} (looked for {scene}_{id}.pincam and ±0.001)"
                    ),
                )
            })?;
        let ks = std::fs::read_to_string(&kp)
            .map_err(|e| Error::at(&kp, format!("cannot read: {e}")))?;
        let kv = parse_numbers(&kp, ks.trim(), 6, 1)?;
        let k = Camera::intrinsic_from(kv[2], kv[3], kv[4], kv[5]);
        check_intrinsic(&k, &kp)?;
        let pose = traj.get(&ts_key(ts)).map(|p| p.1).or_else(|| {
            traj.range(ts_key(ts) - 5..=ts_key(ts) + 5)
                .find(|(_, (t, _))| (t - ts).abs() <= 0.005)
                .map(|(_, p)| p.1)
        });
        let Some(c2w) = pose else {
            warnings.push(format!(
                "{}: skipped frame {id}: no trajectory entry within 0.005 s",
                tpath.display()
            ));
            continue;
        };
        if c2w.iter().any(|v| !v.is_finite()) {
            warnings.push(format!(
                "{}: skipped frame {id} with a non-finite pose",
                tpath.display()
            ));
            continue;
        }
        let rgb = rgbdir.join(format!("{scene}_{id}.png"));
        if !rgb.exists() {
            return Err(Error::at(
                &rgb,
                "colour frame not found (mismatched frame counts between lowres_wide and lowres_depth)",
            ));
        }
        frames.push(Frame {
            name: id.clone(),
            rgb_path: rgb,
            depth_path: Some(ddir.join(format!("{scene}_{id}.png"))),
            depth_scale: 1000.0,
            camera: Camera {
                intrinsic: k,
                cam_to_world: a * c2w,
            },
        });
    }
    if frames.is_empty() {
        return Err(Error::at(&fdir, "empty scene: every frame was skipped"));
    }
    let boxes = read_annotation(&dir.join(format!("{scene}_3dod_annotation.json")), &a)?;
    Ok(Scene {
        name: scene.to_string(),
        layout: Layout::Arkit,
        frames,
        boxes,
        classes: ARKIT_CLASSES.iter().map(|s| s.to_string()).collect(),
        axis_align: a,
        warnings,
    })
}

fn json_vec(path: &Path, v: &serde_json::Value, key: &str, n: usize, i: usize) -> Result<Vec<f64>> {
    let arr = v
        .get(key)
        .and_then(|x| x.as_array())
        .ok_or_else(|| Error::at(path, format!("box {i}: missing '{key}'")))?;
    let out: Vec<f64> = arr.iter().filter_map(|x| x.as_f64()).collect();
    if out.len() != n || arr.len() != n {
        return Err(Error::at(
            path,
            format!("box {i}: '{key}' must hold {n} numbers"),
        ));
    }
    Ok(out)
}

/// Reads `<scene>_3dod_annotation.json`, mapping oriented boxes to the axis-aligned boxes of their extent in
/// the aligned frame (`a` maps raw to aligned).
pub fn read_annotation(path: &Path, a: &Matrix4<f64>) -> Result<Vec<GtBox>> {
    let s = std::fs::read_to_string(path)
        .map_err(|e| Error::at(path, format!("cannot read annotation: {e}")))?;
    let j: serde_json::Value =
        serde_json::from_str(&s).map_err(|e| Error::at(path, format!("invalid JSON: {e}")))?;
    let data = j
        .get("data")
        .and_then(|d| d.as_array())
        .ok_or_else(|| Error::at(path, "missing the 'data' list"))?;
    let ar = a.fixed_view::<3, 3>(0, 0).into_owned();
    let at = Vector3::new(a[(0, 3)], a[(1, 3)], a[(2, 3)]);
    let mut boxes = Vec::new();
    for (i, item) in data.iter().enumerate() {
        let label = item
            .get("label")
            .and_then(|l| l.as_str())
            .ok_or_else(|| Error::at(path, format!("box {i}: missing 'label'")))?;
        let lab = arkit_label(label).ok_or_else(|| {
            Error::at(
                path,
                format!("box {i}: unknown label '{label}' (not one of the 17 ARKitScenes classes)"),
            )
        })?;
        let obb = item
            .get("segments")
            .and_then(|s| s.get("obbAligned"))
            .ok_or_else(|| Error::at(path, format!("box {i}: missing segments.obbAligned")))?;
        let c = json_vec(path, obb, "centroid", 3, i)?;
        let l = json_vec(path, obb, "axesLengths", 3, i)?;
        let r = json_vec(path, obb, "normalizedAxes", 9, i)?;
        if l.iter().any(|&x| !(x > 0.0 && x.is_finite())) {
            return Err(Error::at(path, format!("box {i}: non-positive size {l:?}")));
        }
        let rows = Matrix3::from_row_slice(&r);
        // world direction of box axis j is row j; in the aligned frame it is A_r · row_j
        let mut size = [0.0; 3];
        for ax in 0..3 {
            for jx in 0..3 {
                let dir = ar * Vector3::new(rows[(jx, 0)], rows[(jx, 1)], rows[(jx, 2)]);
                size[ax] += dir[ax].abs() * l[jx];
            }
        }
        let cen = ar * Vector3::new(c[0], c[1], c[2]) + at;
        boxes.push(GtBox {
            center: [cen.x, cen.y, cen.z],
            size,
            label: lab,
        });
    }
    Ok(boxes)
}
