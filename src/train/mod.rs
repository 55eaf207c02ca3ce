//! Training: AdamW with parameter groups, clipping and MultiStepLR ([`optim`]), atomic safetensors
//! checkpoints with bit-identical resume ([`checkpoint`]), and the training loop with its run directory
//! ([`trainer`]).

pub mod checkpoint;
pub mod optim;
pub mod trainer;
