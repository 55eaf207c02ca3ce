//! Evaluation: indoor mAP with mmdet3d semantics (docs/reference.md, "Evaluation: matching").

pub mod detect;
pub mod map;
