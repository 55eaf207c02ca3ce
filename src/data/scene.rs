//! The scene type every reader produces: frames (RGB, optional depth, intrinsic, camera-to-world pose in the
//! axis-aligned frame) and ground-truth axis-aligned boxes.

use std::path::PathBuf;

use nalgebra::Matrix4;

use crate::data::io::{DepthMap, read_depth_png, read_rgb};
use crate::error::Result;
use crate::geometry::{Aabb, Camera};

/// Which on-disk layout a scene came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Layout {
    /// ScanNet `posed_images` + `scannet_instance_data`.
    Scannet,
    /// ARKitScenes raw 3DOD layout.
    Arkit,
}

/// One posed frame. Pixels are loaded on demand with [`Scene::load_rgb`] and [`Scene::load_depth`].
#[derive(Clone, Debug)]
pub struct Frame {
    /// Frame id (file stem).
    pub name: String,
    /// Colour image file.
    pub rgb_path: PathBuf,
    /// Depth image file (uint16 PNG), if any.
    pub depth_path: Option<PathBuf>,
    /// Depth units per metre in the PNG (1000: millimetres).
    pub depth_scale: f64,
    /// Intrinsic and camera-to-world pose in the axis-aligned scene frame.
    pub camera: Camera,
}

/// A ground-truth axis-aligned box in the scene frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GtBox {
    /// Centre (x, y, z) in metres.
    pub center: [f64; 3],
    /// Size (dx, dy, dz) in metres, all positive.
    pub size: [f64; 3],
    /// Class label (index into [`Scene::classes`]).
    pub label: usize,
}

impl GtBox {
    /// As min/max corners.
    pub fn aabb(&self) -> Aabb {
        Aabb::from_center_size(self.center, self.size)
    }
}

/// A scene: its frames, boxes and class list.
#[derive(Clone, Debug)]
pub struct Scene {
    /// Scene id (e.g. `scene0000_00`).
    pub name: String,
    /// The layout it was read from.
    pub layout: Layout,
    /// Frames in file order (frames with non-finite poses already dropped).
    pub frames: Vec<Frame>,
    /// Ground-truth boxes in the axis-aligned frame.
    pub boxes: Vec<GtBox>,
    /// Class names, indexed by label.
    pub classes: Vec<String>,
    /// The raw-to-aligned transform that was applied to poses (and ARKit boxes).
    pub axis_align: Matrix4<f64>,
    /// Non-fatal problems met while reading (skipped frames, dropped boxes).
    pub warnings: Vec<String>,
}

impl Scene {
    /// Decodes frame `i`'s colour image.
    pub fn load_rgb(&self, i: usize) -> Result<image::RgbImage> {
        read_rgb(&self.frames[i].rgb_path)
    }
    /// Decodes frame `i`'s depth in metres, if the frame has depth.
    pub fn load_depth(&self, i: usize) -> Result<Option<DepthMap>> {
        let f = &self.frames[i];
        f.depth_path
            .as_ref()
            .map(|p| read_depth_png(p, f.depth_scale))
            .transpose()
    }
}
