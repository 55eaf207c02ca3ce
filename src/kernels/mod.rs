//! Compute kernels: raw-slice forward and backward functions only (docs/architecture.md, "Module map"). The
//! graph ops that call them are in `ops` (and `nn`); nothing here records a graph, and a test keeps it so
//! (tests/it/layout.rs). `unsafe` lives only here, each block with the reason it is sound. Every loop is
//! rayon-parallel over fixed partitions, so results do not depend on the thread count.
//!
//! - `gemm/`: the one GEMM entry point (f64, tall products and CPUs without AVX2 + FMA on faer) and the packed
//!   f32 GEMM: `kernel` (which microkernel), `microkernel` (the contracts), `avx512`, `avx2`, `pack`, `driver`,
//!   `broadcast` (the broadcast product of the conv path).
//! - `conv/`: 2D and 3D convolutions and their transposes: `policy` picks the path per conv and pass
//!   (`im2col`, `direct`, `broadcast`, `patchwise`), `forward` and `backward` are the entry points.
//! - `norm`: batch norm passes and the per-channel affine map; `pool`: max pooling and resizing; `sample`:
//!   bilinear and trilinear stencils; `fusion`: the multi-view voxel fusion passes; `reduce`: axis sums.
//! - `simd`: the instruction set of the elementwise loops; `alloc`: the recycling allocator and buffers filled in
//!   parallel (docs/architecture.md "Buffers filled in parallel"); `tuning`: the switchboard of every knob and
//!   per-shape rule (docs/architecture.md, "Tuning").

pub mod alloc;
pub mod conv;
pub mod fusion;
pub mod gemm;
pub mod norm;
pub mod pool;
pub mod reduce;
pub mod sample;
pub mod simd;
pub mod tuning;
