//! Evaluation: indoor mAP with mmdet3d semantics (reference §3).

pub mod detect;
pub mod map;
