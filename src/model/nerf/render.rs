//! Ray sampling and volume rendering (docs/reference.md, "NeRF rendering", `raw2outputs`): stratified uniform
//! depths, inverse-CDF
//! importance depths, α = 1 − exp(−σ) (no interval length), T_j = Π_{i<j}(1 − α_i + 1e−10), w = α·T,
//! rgb = Σ w·c, depth = Σ w·z / (Σ w + 1e−8) clamped to the sampled range, and the masked photometric and depth
//! losses.

use crate::tensor::{Float, SeededRng, Tensor};

/// `n` depths per ray in [near, far]: linspace, jittered uniformly within [mid_{j−1}, mid_j] (half intervals at
/// the ends) when `rng` is given (training), exact at test. Row-major (rays, n).
pub fn stratified_depths(
    rays: usize,
    n: usize,
    near: f64,
    far: f64,
    rng: Option<&mut SeededRng>,
) -> Vec<f64> {
    let base: Vec<f64> = (0..n)
        .map(|j| near + (far - near) * j as f64 / (n.max(2) - 1) as f64)
        .collect();
    let mut out = Vec::with_capacity(rays * n);
    match rng {
        None => (0..rays).for_each(|_| out.extend_from_slice(&base)),
        Some(rng) => {
            for _ in 0..rays {
                for j in 0..n {
                    let lo = if j == 0 {
                        base[0]
                    } else {
                        0.5 * (base[j - 1] + base[j])
                    };
                    let hi = if j == n - 1 {
                        base[n - 1]
                    } else {
                        0.5 * (base[j] + base[j + 1])
                    };
                    out.push(lo + (hi - lo) * rng.uniform());
                }
            }
        }
    }
    out
}

/// What volume rendering returns.
pub struct Rendered<T: Float> {
    /// Colour per ray (R, 3).
    pub rgb: Tensor<T>,
    /// Depth per ray (R).
    pub depth: Tensor<T>,
    /// Sample weights (R, S).
    pub weights: Tensor<T>,
}

/// `raw2outputs`: σ (R, S), colours (R, S, 3), sample depths `z` (R·S, constant) -> rgb, depth, weights, as the
/// reference computes them.
pub fn volume_render<T: Float>(sigma: &Tensor<T>, rgb: &Tensor<T>, z: &[f64]) -> Rendered<T> {
    volume_render_floor(sigma, rgb, z, 0.0)
}

/// [`volume_render`] with depth = Σ w·z / (max(Σ w, `floor`) + 1e−8): `nerf.depth_weight_floor`
/// (docs/decisions.md, "NeRF couplings") bounds the depth's gradient on nearly empty rays by 1 / floor; 0 is
/// the reference.
pub fn volume_render_floor<T: Float>(
    sigma: &Tensor<T>,
    rgb: &Tensor<T>,
    z: &[f64],
    floor: f64,
) -> Rendered<T> {
    let (r, s) = (sigma.dim(0), sigma.dim(1));
    let alpha = sigma.neg().exp().neg().add_scalar(1.0);
    let trans = alpha.neg().add_scalar(1.0 + 1e-10).cumprod(1, true);
    let weights = alpha.mul(&trans);
    let col = weights.unsqueeze(2).mul(rgb).sum_axis(1, false);
    let zt = Tensor::<T>::from_f64s(z, &[r, s]);
    let (zmin, zmax) = z
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
            (a.min(v), b.max(v))
        });
    let depth = weights
        .mul(&zt)
        .sum_axis(1, false)
        .div(&guarded(weights.sum_axis(1, false), floor).add_scalar(1e-8))
        .clamp(zmin, zmax);
    Rendered {
        rgb: col,
        depth,
        weights,
    }
}

/// max(`total`, `floor`), or `total` itself (the same graph) when the floor is 0.
fn guarded<T: Float>(total: Tensor<T>, floor: f64) -> Tensor<T> {
    if floor > 0.0 {
        total.clamp(floor, f64::INFINITY)
    } else {
        total
    }
}

/// Masked losses (docs/reference.md, "NeRF rendering"): Σ mask·‖rgb − gt‖² / (Σ mask + 1e−6) and
/// Σ m_d·|d − gt_d| / (Σ m_d + 1e−6), where m_d = mask ∧ gt_d > 0 (a ray without ground-truth depth, from a
/// view without a depth map, has no depth term; with depth everywhere m_d = mask).
pub fn masked_losses<T: Float>(
    out: &Rendered<T>,
    gt_rgb: &[f64],
    gt_depth: &[f64],
    mask: &[bool],
) -> (Tensor<T>, Tensor<T>) {
    let r = mask.len();
    let weights = |m: Vec<f64>| {
        let denom = m.iter().sum::<f64>() + 1e-6;
        (Tensor::<T>::from_f64s(&m, &[r]), 1.0 / denom)
    };
    let (mt, scale) = weights(mask.iter().map(|&b| b as u8 as f64).collect());
    let diff = out.rgb.sub(&Tensor::from_f64s(gt_rgb, &[r, 3]));
    let l_rgb = diff
        .mul(&diff)
        .sum_axis(1, false)
        .mul(&mt)
        .sum_all()
        .mul_scalar(scale);
    let (md, scale_d) = weights(
        mask.iter()
            .zip(gt_depth)
            .map(|(&b, &d)| (b && d > 0.0) as u8 as f64)
            .collect(),
    );
    let l_depth = out
        .depth
        .sub(&Tensor::from_f64s(gt_depth, &[r]))
        .abs()
        .mul(&md)
        .sum_all()
        .mul_scalar(scale_d);
    (l_rgb, l_depth)
}
