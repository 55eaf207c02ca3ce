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
    /// e^x, with results below the smallest normal number flushed to zero. f32: an inline polynomial
    /// (Cephes `expf`, within 2 ulp), so that elementwise loops do not call libm per element; f64: libm.
    fn exp_ftz(self) -> Self;
}

/// Cephes-style e^x in f32: x = n·ln2 + r with |r| ≤ ln2/2, a degree-6 polynomial in r, scaled by 2^n through
/// the exponent bits. NaN stays NaN, results below f32::MIN_POSITIVE are 0, above f32::MAX infinity.
#[inline(always)]
fn expf_poly(x: f32) -> f32 {
    if x.is_nan() {
        return x;
    }
    if x < -87.336_55 {
        return 0.0;
    }
    if x > 88.722_83 {
        return f32::INFINITY;
    }
    let n = (x * std::f32::consts::LOG2_E + 0.5).floor();
    let r = x - n * 0.693_359_4 + n * 2.121_944_4e-4;
    let z = r * r;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 0.166_666_65)
        * r
        + 0.5;
    let y = p * z + r + 1.0;
    // 2^n for n in [-126, 128]: n = 128 only where y < 1 keeps the product finite, so split the scale in two
    let n = n as i32;
    let half = n / 2;
    let s1 = f32::from_bits(((half + 127) as u32) << 23);
    let s2 = f32::from_bits(((n - half + 127) as u32) << 23);
    y * s1 * s2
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
    #[inline(always)]
    fn exp_ftz(self) -> Self {
        expf_poly(self)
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
    #[inline(always)]
    fn exp_ftz(self) -> Self {
        if self < f64::MIN_POSITIVE.ln() {
            0.0
        } else {
            self.exp()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f32_exp_is_within_two_ulp_of_f64_exp() {
        let mut worst = 0.0f64;
        let mut x = -87.0f32;
        while x < 88.5 {
            let want = (x as f64).exp();
            let got = x.exp_ftz() as f64;
            let ulp = (want as f32).abs() as f64 * f32::EPSILON as f64;
            worst = worst.max((got - want).abs() / ulp.max(f32::MIN_POSITIVE as f64));
            x += 0.001_37;
        }
        assert!(worst <= 2.0, "worst error {worst} ulp");
        assert_eq!(0.0f32.exp_ftz(), 1.0);
        assert_eq!((-100.0f32).exp_ftz(), 0.0);
        assert_eq!(100.0f32.exp_ftz(), f32::INFINITY);
        assert!(f32::NAN.exp_ftz().is_nan());
        assert_eq!((-800.0f64).exp_ftz(), 0.0);
    }
}
