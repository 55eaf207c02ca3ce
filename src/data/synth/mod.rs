//! The synthetic scene generator behind `go-n3rdet synth`: procedurally furnished rooms, ray-cast RGB and
//! depth along a scanning path, written in the ScanNet or the ARKitScenes layout with a non-identity
//! axis-align matrix (a random rotation about z plus a translation), so the alignment path is always exercised.
//! The same options give byte-identical files.

pub mod render;
pub mod room;

use std::path::Path;

use nalgebra::{Matrix4, Vector3};

use crate::data::classes::{ARKIT_CLASSES, SCANNET_NYU40, arkit_of_scannet};
use crate::data::io::{
    encode_depth_png, encode_jpeg, encode_npy_f64, encode_png, format_matrix4, write_atomic,
};
use crate::data::scene::{GtBox, Layout};
use crate::error::{Error, Result};
use crate::geometry::Camera;
use crate::geometry::camera::{matrix_to_axis_angle, rigid_inverse, z_rotation_translation};
pub use render::{RenderedView, render_view};
pub use room::Room;

/// What to generate.
#[derive(Clone, Debug)]
pub struct SynthOptions {
    /// Number of scenes.
    pub scenes: usize,
    /// Views per scene.
    pub views: usize,
    /// Seed: the same seed gives byte-identical files.
    pub seed: u64,
    /// Image width in pixels.
    pub width: usize,
    /// Image height in pixels.
    pub height: usize,
    /// Output layout.
    pub layout: Layout,
    /// Splits to fill (e.g. ["train", "val"]); see [`split_of`].
    pub splits: Vec<String>,
}

impl Default for SynthOptions {
    fn default() -> Self {
        Self {
            scenes: 4,
            views: 30,
            seed: 0,
            width: 320,
            height: 240,
            layout: Layout::Scannet,
            splits: vec!["train".into(), "val".into()],
        }
    }
}

/// One generated scene before rendering: the room, its cameras (camera-to-aligned-world) and boxes.
#[derive(Clone, Debug)]
pub struct SynthScene {
    /// Scene id.
    pub name: String,
    /// Split it belongs to.
    pub split: String,
    /// The room.
    pub room: Room,
    /// Cameras in the aligned frame.
    pub cameras: Vec<Camera>,
    /// Raw-to-aligned transform written with the scene.
    pub axis_align: Matrix4<f64>,
    /// Ground-truth boxes (ScanNet labels), one per object, in object order.
    pub boxes: Vec<GtBox>,
}

/// The split of scene `index` of `n`: one split takes all; with several, the last gets
/// max(1, round(20% of n)) scenes (the validation share) and the others share the rest in turn.
pub fn split_of(index: usize, n: usize, splits: &[String]) -> String {
    match splits.len() {
        0 => "train".into(),
        1 => splits[0].clone(),
        k => {
            let last = ((n as f64 * 0.2).round() as usize).clamp(1, n.saturating_sub(1).max(1));
            if index >= n - last.min(n) {
                splits[k - 1].clone()
            } else {
                splits[index % (k - 1)].clone()
            }
        }
    }
}

/// Scene id of scene `index` in a layout.
pub fn scene_name(layout: Layout, index: usize) -> String {
    match layout {
        Layout::Scannet => format!("scene{index:04}_00"),
        Layout::Arkit => format!("{}", 40_000_000 + index),
    }
}

/// The pinhole intrinsic of the synthetic camera: 60° horizontal field of view, centred principal point.
pub fn synth_intrinsic(width: usize, height: usize) -> Matrix4<f64> {
    let f = (width as f64 / 2.0) / (30f64.to_radians()).tan();
    Camera::intrinsic_from(f, f, width as f64 / 2.0, height as f64 / 2.0)
}

/// Builds scene `index` (geometry only).
pub fn build_scene(opts: &SynthOptions, index: usize) -> SynthScene {
    let (mut room, mut rng) = room::generate_room(opts.seed, index);
    let poses = room::camera_path(&room, opts.views, &mut rng);
    let eyes: Vec<Vector3<f64>> = poses
        .iter()
        .map(|p| Vector3::new(p[(0, 3)], p[(1, 3)], p[(2, 3)]))
        .collect();
    room::furnish(&mut room, index, &eyes, &mut rng);
    let k = synth_intrinsic(opts.width, opts.height);
    let cameras = poses
        .into_iter()
        .map(|p| Camera {
            intrinsic: k,
            cam_to_world: p,
        })
        .collect();
    let yaw = rng.uniform_range(-std::f64::consts::PI, std::f64::consts::PI);
    let t = Vector3::new(
        rng.uniform_range(-3.0, 3.0),
        rng.uniform_range(-3.0, 3.0),
        rng.uniform_range(-0.3, 0.3),
    );
    let axis_align = z_rotation_translation(yaw, t);
    let boxes = room
        .objects
        .iter()
        .map(|o| {
            let a = o.aabb();
            GtBox {
                center: a.center(),
                size: a.size(),
                label: o.label,
            }
        })
        .collect();
    SynthScene {
        name: scene_name(opts.layout, index),
        split: split_of(index, opts.scenes, &opts.splits),
        room,
        cameras,
        axis_align,
        boxes,
    }
}

/// Renders every view of a scene.
pub fn render_scene(s: &SynthScene, width: usize, height: usize) -> Vec<RenderedView> {
    s.cameras
        .iter()
        .map(|c| render_view(&s.room, c, width, height))
        .collect()
}

/// Generates one training scene (`scene0000_00`, ScanNet layout) of `views` views at `width` x `height` under
/// `out` and reads it back: the fixture of benches and tests.
pub fn one_scene(
    out: &Path,
    views: usize,
    width: usize,
    height: usize,
    seed: u64,
) -> Result<crate::data::scene::Scene> {
    let opts = SynthOptions {
        scenes: 1,
        views,
        seed,
        width,
        height,
        layout: Layout::Scannet,
        splits: vec!["train".into()],
    };
    generate(out, &opts, &|_, _| {})?;
    crate::data::scannet::read_scene(out, "scene0000_00")
}

/// Generates and writes all scenes under `out`, calling `progress(done, total)` after each scene.
pub fn generate(
    out: &Path,
    opts: &SynthOptions,
    progress: &dyn Fn(usize, usize),
) -> Result<Vec<SynthScene>> {
    if opts.scenes == 0 || opts.views == 0 {
        return Err(Error::msg("synth: --scenes and --views must be at least 1"));
    }
    if opts.width < 16 || opts.height < 16 {
        return Err(Error::msg(format!(
            "synth: image size {}x{} is too small (at least 16x16)",
            opts.width, opts.height
        )));
    }
    std::fs::create_dir_all(out)
        .map_err(|e| Error::at(out, format!("cannot create output directory: {e}")))?;
    let mut all = Vec::new();
    for i in 0..opts.scenes {
        let s = build_scene(opts, i);
        let views = render_scene(&s, opts.width, opts.height);
        match opts.layout {
            Layout::Scannet => write_scannet(out, &s, &views)?,
            Layout::Arkit => write_arkit(out, &s, &views, opts)?,
        }
        all.push(s);
        progress(i + 1, opts.scenes);
    }
    if opts.layout == Layout::Scannet {
        let mut splits: Vec<&str> = opts.splits.iter().map(|s| s.as_str()).collect();
        if splits.is_empty() {
            splits.push("train");
        }
        for sp in splits {
            let names: Vec<&str> = all
                .iter()
                .filter(|s| s.split == sp)
                .map(|s| s.name.as_str())
                .collect();
            let mut text = names.join("\n");
            text.push('\n');
            write_atomic(
                &out.join("meta_data").join(format!("scannetv2_{sp}.txt")),
                text.as_bytes(),
            )?;
        }
    }
    Ok(all)
}

/// Writes one scene in the ScanNet layout (docs/reference.md, "ScanNet layout"). Poses are written
/// camera-to-raw-world:
/// T = A⁻¹ · pose_aligned.
pub fn write_scannet(out: &Path, s: &SynthScene, views: &[RenderedView]) -> Result<()> {
    let dir = out.join("posed_images").join(&s.name);
    let a_inv = rigid_inverse(&s.axis_align);
    write_atomic(
        &dir.join("intrinsic.txt"),
        format_matrix4(&s.cameras[0].intrinsic).as_bytes(),
    )?;
    for (i, (cam, v)) in s.cameras.iter().zip(views).enumerate() {
        write_atomic(&dir.join(format!("{i:05}.jpg")), &encode_jpeg(&v.rgb, 95))?;
        write_atomic(
            &dir.join(format!("{i:05}.png")),
            &encode_depth_png(&v.depth, 1000.0),
        )?;
        write_atomic(
            &dir.join(format!("{i:05}.txt")),
            format_matrix4(&(a_inv * cam.cam_to_world)).as_bytes(),
        )?;
    }
    let inst = out.join("scannet_instance_data");
    let rows: Vec<f64> = s
        .boxes
        .iter()
        .flat_map(|b| {
            [
                b.center[0],
                b.center[1],
                b.center[2],
                b.size[0],
                b.size[1],
                b.size[2],
                SCANNET_NYU40[b.label] as f64,
            ]
        })
        .collect();
    write_atomic(
        &inst.join(format!("{}_aligned_bbox.npy", s.name)),
        &encode_npy_f64(&[s.boxes.len(), 7], &rows),
    )?;
    let a: Vec<f64> = (0..16).map(|i| s.axis_align[(i / 4, i % 4)]).collect();
    write_atomic(
        &inst.join(format!("{}_axis_align_matrix.npy", s.name)),
        &encode_npy_f64(&[4, 4], &a),
    )
}

/// Timestamp string of ARKit frame `i`.
pub fn arkit_timestamp(i: usize) -> String {
    format!("{:.3}", 100.0 + 0.1 * i as f64)
}

/// Writes one scene in the ARKitScenes raw 3DOD layout (see [`crate::data::arkit`]): PNG colour and depth,
/// `.pincam` intrinsics, a world-to-camera trajectory in the raw frame, oriented boxes in the raw frame (only
/// classes ARKitScenes has), and the axis-align matrix.
pub fn write_arkit(
    out: &Path,
    s: &SynthScene,
    views: &[RenderedView],
    opts: &SynthOptions,
) -> Result<()> {
    let split_dir = if s.split == "val" {
        "Validation"
    } else {
        "Training"
    };
    let dir = out.join(split_dir).join(&s.name);
    let fdir = dir.join(format!("{}_frames", s.name));
    let a_inv = rigid_inverse(&s.axis_align);
    let mut traj = String::new();
    for (i, (cam, v)) in s.cameras.iter().zip(views).enumerate() {
        let ts = arkit_timestamp(i);
        write_atomic(
            &fdir
                .join("lowres_wide")
                .join(format!("{}_{ts}.png", s.name)),
            &encode_png(&v.rgb),
        )?;
        write_atomic(
            &fdir
                .join("lowres_depth")
                .join(format!("{}_{ts}.png", s.name)),
            &encode_depth_png(&v.depth, 1000.0),
        )?;
        let (fx, fy, cx, cy) = cam.fxfycxcy();
        let pincam = format!("{} {} {fx} {fy} {cx} {cy}\n", opts.width, opts.height);
        write_atomic(
            &fdir
                .join("lowres_wide_intrinsics")
                .join(format!("{}_{ts}.pincam", s.name)),
            pincam.as_bytes(),
        )?;
        let w2c = rigid_inverse(&(a_inv * cam.cam_to_world));
        let r = matrix_to_axis_angle(&w2c.fixed_view::<3, 3>(0, 0).into_owned());
        traj.push_str(&format!(
            "{ts} {} {} {} {} {} {}\n",
            r.x,
            r.y,
            r.z,
            w2c[(0, 3)],
            w2c[(1, 3)],
            w2c[(2, 3)]
        ));
    }
    write_atomic(&fdir.join("lowres_wide.traj"), traj.as_bytes())?;
    let ar = s.axis_align.fixed_view::<3, 3>(0, 0).into_owned();
    let mut data = Vec::new();
    for b in &s.boxes {
        let Some(lab) = arkit_of_scannet(b.label) else {
            continue;
        };
        let c = a_inv * nalgebra::Vector4::new(b.center[0], b.center[1], b.center[2], 1.0);
        // rows of normalizedAxes are the box axes in raw coordinates: Aᵣᵀ e_j = row j of Aᵣ
        let axes: Vec<f64> = (0..9).map(|i| ar[(i / 3, i % 3)]).collect();
        data.push(serde_json::json!({
            "label": ARKIT_CLASSES[lab],
            "segments": {"obbAligned": {"centroid": [c.x, c.y, c.z], "axesLengths": b.size, "normalizedAxes": axes}}
        }));
    }
    let json = serde_json::to_string_pretty(&serde_json::json!({ "data": data })).expect("json");
    write_atomic(
        &dir.join(format!("{}_3dod_annotation.json", s.name)),
        json.as_bytes(),
    )?;
    let a: Vec<f64> = (0..16).map(|i| s.axis_align[(i / 4, i % 4)]).collect();
    write_atomic(
        &dir.join(format!("{}_axis_align_matrix.npy", s.name)),
        &encode_npy_f64(&[4, 4], &a),
    )
}
