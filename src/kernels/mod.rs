//! Compute kernels with forward and backward: GEMM (faer), tiled im2col convolutions, transposed
//! convolutions, pooling and resizing, batch norm, and bilinear / trilinear sampling. All are rayon-parallel
//! over fixed partitions, so results do not depend on the thread count.

pub mod alloc;
pub mod conv;
pub mod fusion;
pub mod gemm;
pub mod norm;
pub mod packed;
pub mod pool;
pub mod sample;
pub mod simd;
