//! go-n3rdet: a pure-Rust, CPU-only implementation of GO-N3RDet (CVPR 2025), the NeRF-enhanced multi-view indoor
//! 3D object detector, on an in-house tensor type with reverse-mode autodiff.
//!
//! Data flows one way: [`tensor`] values and [`autograd`] graphs, [`ops`] and [`kernels`] that compute on them,
//! [`data`] (scenes, readers, the synthetic generator, the pipeline), [`nn`] and [`model`] (the detector).
//!
//! ```
//! use go_n3rdet::{SeededRng, Tensor};
//! let mut rng = SeededRng::new(0);
//! let x = Tensor::<f32>::randn(&[1, 3, 16, 16], 0.0, 1.0, &mut rng);
//! let w = Tensor::<f32>::randn(&[8, 3, 3, 3], 0.0, 0.1, &mut rng).with_grad();
//! let loss = x.conv2d(&w, None, [1, 1], [1, 1]).relu().mean_all();
//! loss.backward();
//! assert_eq!(w.grad().unwrap().shape(), [8, 3, 3, 3]);
//! ```
//!
//! The library sets no global allocator. A program that wants ours (the system allocator with a cache of large
//! freed blocks, [`kernels::alloc`]; the `go-n3rdet` binary, the benches and the tests use it) declares it:
//!
//! ```ignore
//! #[global_allocator]
//! static GLOBAL: go_n3rdet::kernels::alloc::RecyclingAllocator = go_n3rdet::kernels::alloc::RecyclingAllocator;
//! ```

#![allow(clippy::needless_range_loop, clippy::manual_is_multiple_of)]
#![warn(clippy::too_many_lines)]

pub mod ablate;
pub mod autograd;
pub mod config;
pub mod data;
pub mod demo;
pub mod error;
pub mod eval;
pub mod geometry;
pub mod interchange;
pub mod kernels;
pub mod model;
pub mod nn;
pub mod ops;
pub mod sysinfo;
pub mod tensor;
pub mod train;
pub mod viz;

pub use autograd::{NoGradGuard, no_grad};

pub use tensor::{Float, SeededRng, Tensor};
