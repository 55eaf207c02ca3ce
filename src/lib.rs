//! go-n3rdet: a pure-Rust, CPU-only implementation of GO-N3RDet (CVPR 2025), the NeRF-enhanced multi-view indoor
//! 3D object detector, on an in-house tensor type with reverse-mode autodiff.
//!
//! Data flows one way: [`tensor`] values and [`autograd`] graphs, [`ops`] and [`kernels`] that compute on them.

#![allow(
    clippy::needless_range_loop,
    clippy::too_many_arguments,
    clippy::manual_is_multiple_of
)]

pub mod autograd;
pub mod config;
pub mod data;
pub mod error;
pub mod geometry;
pub mod kernels;
pub mod model;
pub mod nn;
pub mod ops;
pub mod sysinfo;
pub mod tensor;
pub mod viz;

pub use autograd::{NoGradGuard, no_grad};
pub use tensor::{Float, SeededRng, Tensor};
