//! Data-set validation: `go-n3rdet check` (every scene of every split, images fully decoded) and the cheap
//! screening that `train` runs before step 1 (image headers, sizes and file trailers only), so that a broken
//! frame stops a run at its start, named, rather than hours later.
//!
//! Per scene: the reader's own checks (files present, matrices finite and invertible, boxes well-formed, class
//! ids known, frame counts matching); per frame: the pose is finite and rigid (orthonormal rotation within
//! 1e-3, determinant +1), the intrinsic positive and finite, every colour and depth image decodes (or, when
//! screening, has a readable header and a complete file) with the scene's common size; per split list: it
//! names only existing scenes.

use std::collections::BTreeMap;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use rayon::prelude::*;
use serde::Serialize;

use crate::data::io::{read_depth_png, read_rgb};
use crate::data::{Layout, Scene};
use crate::error::{Error, Result};

/// Tolerance of the rigidity test: max |RᵀR − I| and |det R − 1|.
pub const RIGID_TOL: f64 = 1e-3;

/// How serious a finding is: errors make `check` exit 1 and stop training; warnings do neither.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Severity {
    /// The data cannot be used as it is.
    Error,
    /// Usable, but something was skipped or looks off.
    Warning,
}

/// One problem, with the file it is about.
#[derive(Clone, Debug, Serialize)]
pub struct Finding {
    /// Error or warning.
    pub severity: Severity,
    /// The file (or folder) concerned.
    pub file: PathBuf,
    /// What is wrong.
    pub message: String,
}

impl Finding {
    fn new(severity: Severity, file: impl AsRef<Path>, message: impl Into<String>) -> Self {
        Self {
            severity,
            file: file.as_ref().to_path_buf(),
            message: message.into(),
        }
    }
    fn error(file: impl AsRef<Path>, message: impl Into<String>) -> Self {
        Self::new(Severity::Error, file, message)
    }
    fn warning(file: impl AsRef<Path>, message: impl Into<String>) -> Self {
        Self::new(Severity::Warning, file, message)
    }
    fn of_error(e: &Error, fallback: &Path) -> Self {
        Self::error(e.path.as_deref().unwrap_or(fallback), e.message.clone())
    }
}

impl std::fmt::Display for Finding {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let s = match self.severity {
            Severity::Error => "error",
            Severity::Warning => "warning",
        };
        write!(f, "{s}: {}: {}", self.file.display(), self.message)
    }
}

/// What `check` found in one scene.
#[derive(Clone, Debug, Serialize)]
pub struct SceneReport {
    /// Scene id.
    pub scene: String,
    /// The splits that list it.
    pub splits: Vec<String>,
    /// Frames the reader accepted (0 when the scene could not be read).
    pub frames: usize,
    /// GT boxes.
    pub boxes: usize,
    /// Problems, errors first.
    pub findings: Vec<Finding>,
}

impl SceneReport {
    /// Number of findings of `severity`.
    pub fn count(&self, severity: Severity) -> usize {
        self.findings
            .iter()
            .filter(|f| f.severity == severity)
            .count()
    }
}

/// What `check` found in a data set.
#[derive(Clone, Debug, Serialize)]
pub struct CheckReport {
    /// The data root.
    pub root: PathBuf,
    /// The splits checked.
    pub splits: Vec<String>,
    /// Problems with the split lists themselves.
    pub split_findings: Vec<Finding>,
    /// One report per scene, in split-list order.
    pub scenes: Vec<SceneReport>,
}

impl CheckReport {
    /// Number of findings of `severity` over the split lists and every scene.
    pub fn count(&self, severity: Severity) -> usize {
        self.split_findings
            .iter()
            .filter(|f| f.severity == severity)
            .count()
            + self.scenes.iter().map(|s| s.count(severity)).sum::<usize>()
    }
}

/// Reads only what the cheap screening needs: the image's size from its header, and whether the file ends as
/// a complete PNG (an `IEND` chunk) or JPEG (an end-of-image marker near the end) does.
pub fn image_header(path: &Path) -> Result<(u32, u32)> {
    if !path.exists() {
        return Err(Error::at(path, "file not found"));
    }
    let reader = image::ImageReader::open(path)
        .map_err(|e| Error::at(path, format!("cannot open: {e}")))?
        .with_guessed_format()
        .map_err(|e| Error::at(path, format!("cannot read: {e}")))?;
    let format = reader.format();
    let dims = reader
        .into_dimensions()
        .map_err(|e| Error::at(path, format!("cannot read the image header: {e}")))?;
    let mut f =
        std::fs::File::open(path).map_err(|e| Error::at(path, format!("cannot open: {e}")))?;
    let len = f
        .seek(SeekFrom::End(0))
        .map_err(|e| Error::at(path, format!("cannot read: {e}")))?;
    let tail_len = len.min(64);
    let mut tail = vec![0u8; tail_len as usize];
    f.seek(SeekFrom::End(-(tail_len as i64)))
        .and_then(|_| f.read_exact(&mut tail))
        .map_err(|e| Error::at(path, format!("cannot read: {e}")))?;
    let complete = match format {
        Some(image::ImageFormat::Png) => {
            tail.len() >= 8 && &tail[tail.len() - 8..tail.len() - 4] == b"IEND"
        }
        Some(image::ImageFormat::Jpeg) => tail.windows(2).any(|w| w == [0xff, 0xd9]),
        _ => true,
    };
    if !complete {
        return Err(Error::at(
            path,
            "the file is truncated (it does not end as a complete image)",
        ));
    }
    Ok(dims)
}

/// Problems with frame `i`'s pose and intrinsic (finite, rigid, positive focal lengths).
fn camera_findings(scene: &Scene, i: usize) -> Vec<Finding> {
    let f = &scene.frames[i];
    let c = &f.camera;
    let mut out = Vec::new();
    // the pose's own file where the layout has one per frame (ScanNet), else the frame's image
    let pose_file = match scene.layout {
        Layout::Scannet => f.rgb_path.with_extension("txt"),
        Layout::Arkit => f.rgb_path.clone(),
    };
    let m = c.cam_to_world;
    let r = m.fixed_view::<3, 3>(0, 0).into_owned();
    if m.iter().any(|v| !v.is_finite()) {
        out.push(Finding::error(
            &pose_file,
            "the pose has a non-finite entry",
        ));
    } else {
        let err = (r.transpose() * r - nalgebra::Matrix3::identity())
            .abs()
            .max();
        let det = r.determinant();
        if err > RIGID_TOL || (det - 1.0).abs() > RIGID_TOL {
            out.push(Finding::error(
                &pose_file,
                format!(
                    "the pose is not rigid: max |RᵀR − I| = {err:.2e}, det R = {det:.4} (tolerance {RIGID_TOL})"
                ),
            ));
        }
    }
    if let Err(e) = crate::data::scannet::check_intrinsic(&c.intrinsic, &f.rgb_path) {
        out.push(Finding::of_error(&e, &f.rgb_path));
    }
    out
}

/// Decodes (`full`) or screens one image: its size, or the finding that it is unusable.
fn image_size(
    path: &Path,
    depth: Option<f64>,
    full: bool,
) -> std::result::Result<(u32, u32), Finding> {
    let r = match (full, depth) {
        (false, _) => image_header(path),
        (true, None) => read_rgb(path).map(|i| i.dimensions()),
        (true, Some(scale)) => {
            read_depth_png(path, scale).map(|d| (d.width as u32, d.height as u32))
        }
    };
    r.map_err(|e| Finding::of_error(&e, path))
}

/// One frame's own findings and its colour and depth sizes (None when unreadable or absent).
type FrameScreen = (Vec<Finding>, Option<(u32, u32)>, Option<(u32, u32)>);

/// Per-frame findings of a scene that was read: `(frame index, finding)`. The expected colour and depth sizes
/// are the most common ones among the scene's frames.
pub fn frame_findings(scene: &Scene, full: bool) -> Vec<(usize, Finding)> {
    let per_frame: Vec<FrameScreen> = scene
        .frames
        .par_iter()
        .enumerate()
        .map(|(i, f)| {
            let mut found = camera_findings(scene, i);
            let rgb = image_size(&f.rgb_path, None, full)
                .map_err(|e| found.push(e))
                .ok();
            let depth = f.depth_path.as_ref().and_then(|p| {
                image_size(p, Some(f.depth_scale), full)
                    .map_err(|e| found.push(e))
                    .ok()
            });
            (found, rgb, depth)
        })
        .collect();
    let mode = |sizes: Vec<(u32, u32)>| -> Option<(u32, u32)> {
        let mut n: BTreeMap<(u32, u32), usize> = BTreeMap::new();
        for s in sizes {
            *n.entry(s).or_default() += 1;
        }
        n.into_iter()
            .max_by_key(|&(s, c)| (c, std::cmp::Reverse(s)))
            .map(|(s, _)| s)
    };
    let rgb_size = mode(per_frame.iter().filter_map(|p| p.1).collect());
    let depth_size = mode(per_frame.iter().filter_map(|p| p.2).collect());
    let with_depth = scene
        .frames
        .iter()
        .filter(|f| f.depth_path.is_some())
        .count();
    let mut out = Vec::new();
    for (i, (found, rgb, depth)) in per_frame.into_iter().enumerate() {
        let f = &scene.frames[i];
        out.extend(found.into_iter().map(|x| (i, x)));
        if let (Some(s), Some(e)) = (rgb, rgb_size)
            && s != e
        {
            out.push((
                i,
                Finding::error(
                    &f.rgb_path,
                    format!(
                        "colour image is {}x{}, the scene's others are {}x{}",
                        s.0, s.1, e.0, e.1
                    ),
                ),
            ));
        }
        if let (Some(s), Some(e)) = (depth, depth_size)
            && s != e
        {
            out.push((
                i,
                Finding::error(
                    f.depth_path.as_ref().unwrap(),
                    format!(
                        "depth image is {}x{}, the scene's others are {}x{}",
                        s.0, s.1, e.0, e.1
                    ),
                ),
            ));
        }
        if f.depth_path.is_none() && with_depth > 0 {
            out.push((
                i,
                Finding::warning(
                    &f.rgb_path,
                    format!(
                        "no depth image, while {with_depth} other frames of the scene have one"
                    ),
                ),
            ));
        }
    }
    out
}

/// Checks one scene: the reader's checks and then every frame (`full`: decode every image).
pub fn check_scene(root: &Path, id: &str, layout: Layout, full: bool) -> SceneReport {
    let mut report = SceneReport {
        scene: id.to_string(),
        splits: Vec::new(),
        frames: 0,
        boxes: 0,
        findings: Vec::new(),
    };
    match crate::data::read_scene(root, id, layout) {
        Err(e) => report.findings.push(Finding::of_error(&e, root)),
        Ok(scene) => {
            report.frames = scene.frames.len();
            report.boxes = scene.boxes.len();
            let scene_file = scene.frames[0]
                .rgb_path
                .parent()
                .unwrap_or(root)
                .to_path_buf();
            report.findings.extend(
                scene
                    .warnings
                    .iter()
                    .map(|w| Finding::warning(&scene_file, w.clone())),
            );
            report
                .findings
                .extend(frame_findings(&scene, full).into_iter().map(|(_, f)| f));
        }
    }
    report
        .findings
        .sort_by_key(|f| f.severity != Severity::Error);
    report
}

/// The splits that exist under `root`: `train`, `val`, `test` for ScanNet (their lists in `meta_data/`),
/// `train`, `val` for ARKitScenes (`Training/`, `Validation/`).
pub fn existing_splits(root: &Path, layout: Layout) -> Vec<String> {
    let candidates: &[(&str, String)] = &match layout {
        Layout::Scannet => ["train", "val", "test"]
            .map(|s| (s, format!("meta_data/scannetv2_{s}.txt")))
            .to_vec(),
        Layout::Arkit => vec![("train", "Training".into()), ("val", "Validation".into())],
    };
    candidates
        .iter()
        .filter(|(_, p)| root.join(p).exists())
        .map(|(s, _)| s.to_string())
        .collect()
}

/// Checks every scene of `splits` (all existing splits when empty) in parallel; `progress(done, total)` is
/// called after each scene.
pub fn check_dataset(
    root: &Path,
    layout: Layout,
    splits: &[String],
    full: bool,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<CheckReport> {
    if !root.is_dir() {
        return Err(Error::at(root, "data directory not found"));
    }
    let splits = if splits.is_empty() {
        existing_splits(root, layout)
    } else {
        splits.to_vec()
    };
    if splits.is_empty() {
        return Err(Error::at(
            root,
            "no split found (meta_data/scannetv2_{train,val,test}.txt, or Training/ and Validation/ for ARKitScenes)",
        ));
    }
    let mut split_findings = Vec::new();
    let mut order: Vec<String> = Vec::new();
    let mut listed: BTreeMap<String, Vec<String>> = BTreeMap::new();
    for split in &splits {
        match crate::data::split_scene_ids(root, split, layout) {
            Err(e) => split_findings.push(Finding::of_error(&e, root)),
            Ok(ids) => {
                let list = match layout {
                    Layout::Scannet => root.join(format!("meta_data/scannetv2_{split}.txt")),
                    Layout::Arkit => root.to_path_buf(),
                };
                if ids.is_empty() {
                    split_findings.push(Finding::error(
                        &list,
                        format!("split '{split}' lists no scenes"),
                    ));
                }
                for id in ids {
                    let exists = match layout {
                        Layout::Scannet => root.join("posed_images").join(&id).is_dir(),
                        Layout::Arkit => true,
                    };
                    if !exists {
                        split_findings.push(Finding::error(
                            &list,
                            format!("lists scene '{id}', which has no posed_images/{id} folder"),
                        ));
                        continue;
                    }
                    let e = listed.entry(id.clone()).or_default();
                    if e.is_empty() {
                        order.push(id.clone());
                    }
                    e.push(split.clone());
                }
            }
        }
    }
    let done = AtomicUsize::new(0);
    let total = order.len();
    let scenes = order
        .par_iter()
        .map(|id| {
            let mut r = check_scene(root, id, layout, full);
            r.splits = listed[id].clone();
            progress(done.fetch_add(1, Ordering::Relaxed) + 1, total);
            r
        })
        .collect();
    Ok(CheckReport {
        root: root.to_path_buf(),
        splits,
        split_findings,
        scenes,
    })
}

/// The cheap screening before training: every frame's images have a readable header, a complete file and the
/// scene's common size, and its camera is sound. Without `skip_bad`, any bad frame is an error that names
/// every bad file. With it, bad frames are dropped (and scenes left without frames), each with a warning.
pub fn screen_frames(scenes: Vec<Scene>, skip_bad: bool) -> Result<(Vec<Scene>, Vec<String>)> {
    let found: Vec<Vec<(usize, Finding)>> = scenes
        .par_iter()
        .map(|s| {
            frame_findings(s, false)
                .into_iter()
                .filter(|(_, f)| f.severity == Severity::Error)
                .collect()
        })
        .collect();
    let n_bad: usize = found.iter().map(Vec::len).sum();
    if n_bad > 0 && !skip_bad {
        let lines: Vec<String> = found
            .iter()
            .flatten()
            .map(|(_, f)| format!("  {f}"))
            .collect();
        return Err(Error::msg(format!(
            "{n_bad} problem(s) in the data, found before step 1 (run `go-n3rdet check` for a full report, or \
             pass --skip-bad-frames to train without those frames):\n{}",
            lines.join("\n")
        )));
    }
    let mut warnings = Vec::new();
    let mut kept = Vec::new();
    for (mut scene, bad) in scenes.into_iter().zip(found) {
        if bad.is_empty() {
            kept.push(scene);
            continue;
        }
        let drop: std::collections::BTreeSet<usize> = bad.iter().map(|b| b.0).collect();
        for (i, f) in &bad {
            warnings.push(format!(
                "skipped frame {} of {}: {f}",
                scene.frames[*i].name, scene.name
            ));
        }
        let mut i = 0;
        scene.frames.retain(|_| {
            i += 1;
            !drop.contains(&(i - 1))
        });
        if scene.frames.is_empty() {
            warnings.push(format!(
                "dropped scene {}: no usable frame left",
                scene.name
            ));
        } else {
            kept.push(scene);
        }
    }
    if kept.is_empty() {
        return Err(Error::msg(
            "no scene has a usable frame left after skipping the bad ones",
        ));
    }
    Ok((kept, warnings))
}
