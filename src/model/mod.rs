//! The detector, module by module in data-flow order: backbone (ResNet) → fpn → volume (back-projection and
//! PEOM) → neck3d → head (assignment, losses, decoding, NMS) → detector.

pub mod backbone;
pub mod detector;
pub mod fpn;
pub mod head;
pub mod neck3d;
pub mod nerf;
pub mod volume;

pub use detector::Detector;
