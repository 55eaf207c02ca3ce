//! Training: AdamW with parameter groups, clipping and MultiStepLR ([`optim`]), atomic safetensors
//! checkpoints with bit-identical resume ([`checkpoint`]), one step over a batch of scenes ([`batch`]) shared by
//! the processes of a run ([`collective`]; over MPI in `mpi` with the cargo feature), and the training loop with
//! its run directory ([`trainer`]).

pub mod batch;
pub mod checkpoint;
pub mod collective;
#[cfg(feature = "mpi")]
pub mod mpi;
pub mod optim;
pub mod trainer;
