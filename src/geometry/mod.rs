//! Geometry: pinhole cameras and poses, axis-aligned boxes and their IoU, ray–box intersection.

pub mod boxes;
pub mod camera;

pub use boxes::Aabb;
pub use camera::Camera;
