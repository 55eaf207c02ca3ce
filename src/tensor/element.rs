//! The element types a tensor can hold: `f32` (default) and `f64` (reference and gradcheck mode).

use std::fmt::Debug;

/// A floating-point element type usable in tensors, kernels and faer GEMM.
///
/// Implemented for `f32` and `f64` only. All arithmetic in the crate is written against this trait so that the
/// whole detector runs in either precision.
pub trait Float:
    num_traits::Float
    + faer::traits::RealField
    + num_traits::NumAssign
    + Copy
    + Send
    + Sync
    + Debug
    + Default
    + std::iter::Sum
    + 'static
{
    /// Name used in files and messages ("f32" or "f64").
    const NAME: &'static str;
    /// Converts from f64 (rounding to nearest for f32).
    fn from_f64(v: f64) -> Self;
    /// Converts to f64 exactly.
    fn as_f64(self) -> f64;
    /// Converts from a usize count.
    fn from_usize(v: usize) -> Self {
        Self::from_f64(v as f64)
    }
    /// The raw bits widened to u64 (for bit-for-bit comparisons).
    fn to_bits_u64(self) -> u64;
}

impl Float for f32 {
    const NAME: &'static str = "f32";
    #[inline(always)]
    fn from_f64(v: f64) -> Self {
        v as f32
    }
    #[inline(always)]
    fn as_f64(self) -> f64 {
        self as f64
    }
    fn to_bits_u64(self) -> u64 {
        self.to_bits() as u64
    }
}

impl Float for f64 {
    const NAME: &'static str = "f64";
    #[inline(always)]
    fn from_f64(v: f64) -> Self {
        v
    }
    #[inline(always)]
    fn as_f64(self) -> f64 {
        self
    }
    fn to_bits_u64(self) -> u64 {
        self.to_bits()
    }
}
