//! The detector, module by module in data-flow order: backbone (ResNet) → fpn → volume (grid, projection, mean
//! fusion) and peom (PEOM fusion) → nerf (NeRF branch: opacity, DIS, OOM, rendering) → neck3d → head
//! (assignment, losses, decoding, NMS) → detector.

pub mod backbone;
pub mod detector;
pub mod fpn;
pub mod head;
pub mod neck3d;
pub mod nerf;
pub mod peom;
pub mod projection;
pub mod volume;

pub use detector::Detector;
