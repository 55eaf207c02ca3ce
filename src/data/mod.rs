//! Data: the scene type, ScanNet and ARKitScenes readers, the synthetic scene generator, scene previews and the
//! multi-view pipeline that turns a scene into model input.

pub mod arkit;
pub mod check;
pub mod classes;
pub mod io;
pub mod pipeline;
pub mod scannet;
pub mod scene;
pub mod synth;

pub use io::DepthMap;
pub use scene::{Frame, GtBox, Layout, Scene};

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

/// The layout of a data root: ScanNet when `root/posed_images` exists, else ARKitScenes.
pub fn detect_layout(root: &std::path::Path) -> Layout {
    if root.join("posed_images").is_dir() {
        Layout::Scannet
    } else {
        Layout::Arkit
    }
}

/// Scene ids of a split: `meta_data/scannetv2_<split>.txt` (ScanNet) or the `Training` / `Validation` folder
/// for `train` / `val` (ARKitScenes).
pub fn split_scene_ids(
    root: &std::path::Path,
    split: &str,
    layout: Layout,
) -> crate::error::Result<Vec<String>> {
    match layout {
        Layout::Scannet => scannet::read_split(root, split),
        Layout::Arkit => {
            let dir = match split {
                "train" => "Training",
                "val" => "Validation",
                other => {
                    return Err(crate::error::Error::at(
                        root,
                        format!("ARKitScenes has splits train and val, not '{other}'"),
                    ));
                }
            };
            arkit::list_split(root, dir)
        }
    }
}

/// Reads every scene of a split (metadata only; pixels are decoded by the pipeline). An empty split is an error.
pub fn read_split_scenes(
    root: &std::path::Path,
    split: &str,
    layout: Layout,
) -> crate::error::Result<Vec<Scene>> {
    let ids = split_scene_ids(root, split, layout)?;
    if ids.is_empty() {
        return Err(crate::error::Error::at(
            root,
            format!("split '{split}' lists no scenes"),
        ));
    }
    ids.iter().map(|id| read_scene(root, id, layout)).collect()
}
