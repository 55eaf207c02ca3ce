//! Data: the scene type, ScanNet and ARKitScenes readers, the synthetic scene generator, scene previews and the
//! multi-view pipeline that turns a scene into model input.

pub mod arkit;
pub mod classes;
pub mod io;
pub mod pipeline;
pub mod scannet;
pub mod scene;
pub mod synth;

pub use scene::{DepthMap, Frame, GtBox, Layout, Scene};

/// Reads a scene in either layout.
pub fn read_scene(
    root: &std::path::Path,
    scene: &str,
    layout: Layout,
) -> crate::error::Result<Scene> {
    match layout {
        Layout::Scannet => scannet::read_scene(root, scene),
        Layout::Arkit => arkit::read_scene(root, scene),
    }
}
