//! The integration tests, one module per area, linked into one test binary (so the suite links once).
//! Helpers shared by the modules are in `common`.

mod common;

mod ablate;
mod autograd;
mod batch;
mod citations;
mod config_weights;
mod data_check;
mod data_errors;
mod data_geometry;
mod data_pipeline;
mod data_roundtrip;
mod demo;
mod detector;
mod detector_gradcheck;
mod determinism;
mod eval_map;
mod grad_elementwise;
mod grad_kernels;
mod grad_tensor_ops;
mod head;
mod interchange_cli;
mod kernel_reference;
mod layout;
#[cfg(feature = "mpi")]
mod mpi;
mod nerf;
mod nerf_couplings;
mod packed_gemm;
mod peom;
mod preview_golden;
mod torch_fixture;
mod torch_golden;
mod torch_nerf;
mod trace_inputs;
mod train_optim;
mod train_run;
mod tuning;

/// Large freed buffers are reused instead of being returned to the system (`kernels::alloc`).
#[global_allocator]
static GLOBAL: go_n3rdet::kernels::alloc::RecyclingAllocator =
    go_n3rdet::kernels::alloc::RecyclingAllocator;
