//! AdamW with decoupled weight decay and parameter groups by name, global-norm gradient clipping and the
//! MultiStepLR schedule (docs/reference.md, "Optimiser", "Schedule"). The update follows `torch.optim.AdamW`
//! (single-tensor path)
//! operation for operation, so trajectories match PyTorch's.

use std::sync::Mutex;

use rayon::prelude::*;

use crate::config::TrainConfig;
use crate::nn::ParamStore;
use crate::tensor::{Float, Tensor};

/// AdamW hyper-parameters shared by every group.
#[derive(Clone, Debug, PartialEq)]
pub struct AdamWConfig {
    /// Base learning rate (2e-4).
    pub lr: f64,
    /// (β1, β2) = (0.9, 0.999).
    pub betas: (f64, f64),
    /// ε = 1e-8.
    pub eps: f64,
    /// Decoupled weight decay (0.01), applied as p ← p·(1 − lr·wd) with the group's lr.
    pub weight_decay: f64,
    /// Learning-rate multipliers by name: the first rule whose key is contained in the parameter's name wins
    /// (mmengine `paramwise_cfg.custom_keys`; the reference has `backbone` → 0.1).
    pub lr_mult: Vec<(String, f64)>,
}

impl AdamWConfig {
    /// The optimiser settings of a training config.
    pub fn from_train(t: &TrainConfig) -> Self {
        Self {
            lr: t.lr,
            betas: (0.9, 0.999),
            eps: 1e-8,
            weight_decay: t.weight_decay,
            lr_mult: vec![("backbone".to_string(), t.backbone_lr_mult)],
        }
    }

    /// The learning-rate multiplier of a parameter name.
    pub fn mult_of(&self, name: &str) -> f64 {
        self.lr_mult
            .iter()
            .find(|(k, _)| name.contains(k.as_str()))
            .map_or(1.0, |r| r.1)
    }
}

/// Per-parameter optimiser state.
#[derive(Clone, Debug)]
pub struct Moments<T: Float> {
    /// Parameter name.
    pub name: String,
    /// First moment (exp_avg).
    pub m: Vec<T>,
    /// Second moment (exp_avg_sq).
    pub v: Vec<T>,
}

/// AdamW over the trainable entries of a [`ParamStore`].
#[derive(Clone, Debug)]
pub struct AdamW<T: Float> {
    /// Hyper-parameters.
    pub cfg: AdamWConfig,
    /// Steps taken (PyTorch's `state['step']`, the same for every parameter here).
    pub step: u64,
    /// Moments, one per trainable parameter in store order.
    pub moments: Vec<Moments<T>>,
}

impl<T: Float> AdamW<T> {
    /// Zero moments for every trainable parameter of `store`.
    pub fn new(cfg: AdamWConfig, store: &ParamStore<T>) -> Self {
        let moments = store
            .entries()
            .iter()
            .filter(|e| e.trainable)
            .map(|e| Moments {
                name: e.name.clone(),
                m: vec![T::zero(); e.value.numel()],
                v: vec![T::zero(); e.value.numel()],
            })
            .collect();
        Self {
            cfg,
            step: 0,
            moments,
        }
    }

    /// One update with base learning rate `lr` (the schedule's value); parameters without a gradient (unused
    /// in this step) are left alone, as in PyTorch. Gradients are read from the store's leaves.
    pub fn step(&mut self, store: &mut ParamStore<T>, lr: f64) {
        self.step += 1;
        let (b1, b2) = self.cfg.betas;
        let t = self.step as i32;
        let bc1 = 1.0 - b1.powi(t);
        let bc2_sqrt = (1.0 - b2.powi(t)).sqrt();
        let c = |x: f64| T::from_f64(x);
        for mo in &mut self.moments {
            let p = store.get(&mo.name);
            let Some(g) = p.grad() else { continue };
            let lr_g = lr * self.cfg.mult_of(&mo.name);
            let decay = c(1.0 - lr_g * self.cfg.weight_decay);
            let step_size = c(lr_g / bc1);
            let (w1, b2t, w2) = (c(1.0 - b1), c(b2), c(1.0 - b2));
            let (bc2s, eps) = (c(bc2_sqrt), c(self.cfg.eps));
            let g = g.data();
            // elementwise, so chunks run in parallel with the bits of the sequential loop, in one pass over
            // each chunk: exp_avg.lerp_(grad, 1 - b1); exp_avg_sq.mul_(b2).addcmul_(g, g, 1 - b2);
            // param.mul_(1 - lr * wd); denom = exp_avg_sq.sqrt() / sqrt(bc2) + eps;
            // param.addcdiv_(exp_avg, denom, -step_size). Each chunk's moments are its own (an uncontended lock).
            let moments: Vec<Mutex<(&mut [T], &mut [T])>> =
                mo.m.chunks_mut(ADAMW_CHUNK)
                    .zip(mo.v.chunks_mut(ADAMW_CHUNK))
                    .map(Mutex::new)
                    .collect();
            let old = p.data();
            let data = crate::kernels::alloc::par_filled(old.len(), ADAMW_CHUNK, |c, out| {
                let mut guard = moments[c].lock().expect("no AdamW chunk panics");
                let (m, v) = &mut *guard;
                let range = c * ADAMW_CHUNK..c * ADAMW_CHUNK + out.len();
                // zipped slices, so that the loop has no bounds checks and vectorises
                let params = out.iter_mut().zip(&old[range.clone()]);
                for (((d, &p0), &gi), (m, v)) in
                    params.zip(&g[range]).zip(m.iter_mut().zip(v.iter_mut()))
                {
                    *m = *m + w1 * (gi - *m);
                    *v = *v * b2t + w2 * gi * gi;
                    let denom = v.sqrt() / bc2s + eps;
                    *d = p0 * decay - step_size * (*m / denom);
                }
            });
            store
                .set(&mo.name, Tensor::from_vec(data, p.shape()))
                .expect("same shape");
        }
    }
}

/// Elements per parallel chunk of the AdamW update (256 KB of f32).
const ADAMW_CHUNK: usize = 1 << 16;

/// `torch.nn.utils.clip_grad_norm_`: the global L2 norm of all gradients (accumulated in f64 in store order, so
/// it is the same at every thread count); when it exceeds `max_norm` every gradient is scaled by
/// max_norm / (norm + 1e-6). Returns the norm before clipping.
pub fn clip_grad_norm<T: Float>(store: &ParamStore<T>, max_norm: f64) -> f64 {
    let grads: Vec<Tensor<T>> = store
        .entries()
        .iter()
        .filter(|e| e.trainable)
        .filter_map(|e| e.value.grad())
        .collect();
    // torch: norm of the per-tensor norms (each tensor's sum in order; the tensors in parallel)
    let norms: Vec<f64> = grads
        .par_iter()
        .map(|g| {
            g.data()
                .iter()
                .map(|&x| x.as_f64() * x.as_f64())
                .sum::<f64>()
                .sqrt()
        })
        .collect();
    let total = norms.iter().map(|n| n * n).sum::<f64>().sqrt();
    let coef = max_norm / (total + 1e-6);
    if coef < 1.0 {
        for e in store.entries().iter().filter(|e| e.trainable) {
            if let Some(g) = e.value.grad() {
                e.value.set_grad(g.mul_scalar(coef));
            }
        }
    }
    total
}

/// MultiStepLR by epoch: `base · γ^(number of milestones ≤ epoch)`.
pub fn multistep_lr(base: f64, epoch: usize, milestones: &[usize], gamma: f64) -> f64 {
    let k = milestones.iter().filter(|&&m| m <= epoch).count();
    base * gamma.powi(k as i32)
}
