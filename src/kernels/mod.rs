//! Compute kernels with forward and backward, on raw slices, under the thin graph wrappers of `ops` and `nn`.
//! All are rayon-parallel over fixed partitions, so results do not depend on the thread count.
//!
//! - `gemm`: the one GEMM entry point; f32 on our packed microkernels (`packed`), f64, tall MLP-layer
//!   products and CPUs without AVX2 + FMA on faer.
//! - `packed`: the packed f32 GEMM (AVX-512 12x32, AVX2 6x16, chosen at run time) and the broadcast product
//!   that convolutions run on AVX-512 (docs/architecture.md "The packed GEMM").
//! - `conv`: 2D and 3D convolutions and their transposes: im2col, direct, broadcast and patchwise paths, and the
//!   rule that picks one per conv and pass.
//! - `norm`: batch norm (train, train with its ReLU, eval) and the per-channel affine map.
//! - `pool`: max pooling, nearest upsampling, trilinear resize.
//! - `sample`: bilinear and trilinear sampling and `grid_sample`; `fusion`: the multi-view voxel fusion kernels.
//! - `simd`: the instruction set the elementwise loops and per-channel passes run with; `alloc`: the global
//!   allocator with its cache of large blocks, and buffers zeroed and filled in parallel (docs/architecture.md
//!   "Buffers filled in parallel").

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
