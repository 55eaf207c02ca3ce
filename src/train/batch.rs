//! One optimiser step over a batch of B scenes, on one process or shared by the ranks of an MPI job
//! (docs/decisions.md, "Batches"; docs/distributed.md). Each scene runs its own forward and backward pass; the
//! gradients are summed in scene order, left to right, and divided by B; the BN running statistics are updated
//! scene after scene; the logged losses are the means over the scenes. The same code does this at every process
//! count, so a run's bits depend on its batch only.

use std::ops::Range;

use serde::{Deserialize, Serialize};

use super::collective::Collective;
use super::optim::{AdamW, clip_grad_norm};
use crate::data::pipeline::ViewBatch;
use crate::error::{Error, Result};
use crate::kernels::norm::BatchStats;
use crate::model::detector::Detector;
use crate::nn::{Ctx, ParamStore, layers::apply_running_stats};
use crate::tensor::{Float, Tensor};

/// Where each trainable parameter's gradient sits in one flat vector (store order).
#[derive(Clone, Debug)]
pub struct GradLayout {
    /// (name, offset, shape) per trainable entry.
    slots: Vec<(String, usize, Vec<usize>)>,
    /// Total length.
    pub len: usize,
}

impl GradLayout {
    /// The layout of `store`'s trainable entries.
    pub fn of<T: Float>(store: &ParamStore<T>) -> Self {
        let mut len = 0;
        let slots = store
            .entries()
            .iter()
            .filter(|e| e.trainable)
            .map(|e| {
                let slot = (e.name.clone(), len, e.value.shape().to_vec());
                len += e.value.numel();
                slot
            })
            .collect();
        Self { slots, len }
    }

    /// The store's gradients as one vector (zeros where a parameter got none) and which parameters got one.
    pub fn gather<T: Float>(&self, store: &ParamStore<T>) -> (Vec<T>, Vec<bool>) {
        let mut flat = vec![T::zero(); self.len];
        let present = self
            .slots
            .iter()
            .map(|(name, off, _)| match store.get(name).grad() {
                Some(g) => {
                    flat[*off..*off + g.numel()].copy_from_slice(g.data());
                    true
                }
                None => false,
            })
            .collect();
        (flat, present)
    }

    /// Sets the gradients of the parameters marked `present` from `flat`; the others get none.
    pub fn scatter<T: Float>(&self, store: &ParamStore<T>, flat: &[T], present: &[bool]) {
        for ((name, off, shape), &p) in self.slots.iter().zip(present) {
            let t = store.get(name);
            if p {
                let n: usize = shape.iter().product();
                t.set_grad(Tensor::from_vec(flat[*off..*off + n].to_vec(), shape));
            } else {
                t.zero_grad();
            }
        }
    }
}

/// Rank `j`'s part of a vector of `len` elements cut into `n` contiguous parts (the first `len % n` one longer).
pub fn segment(len: usize, n: usize, j: usize) -> Range<usize> {
    let (q, r) = (len / n, len % n);
    let start = j * q + j.min(r);
    start..start + q + usize::from(j < r)
}

/// The gradient bytes that rank `rank` of `n` sends in one step of `b` scenes per rank over a gradient of
/// `len` elements of `width` bytes (docs/scaling.md, "Communication model"): part j of each of its scenes'
/// gradients to every other rank j, then its own summed part to every other rank. The per-scene records add a
/// few kB.
pub fn gradient_bytes_sent(len: usize, n: usize, b: usize, rank: usize, width: usize) -> u64 {
    let others: usize = (0..n)
        .filter(|&j| j != rank)
        .map(|j| segment(len, n, j).len())
        .sum();
    ((b * others + (n - 1) * segment(len, n, rank).len()) * width) as u64
}

/// Exact wire form of a slice: f32 as 4 bytes, f64 as 8 (little-endian).
fn encode<T: Float>(xs: &[T], out: &mut Vec<u8>) {
    if T::NAME == "f32" {
        xs.iter()
            .for_each(|x| out.extend_from_slice(&(x.as_f64() as f32).to_le_bytes()));
    } else {
        xs.iter()
            .for_each(|x| out.extend_from_slice(&x.as_f64().to_le_bytes()));
    }
}

fn decode<T: Float>(bytes: &[u8]) -> Vec<T> {
    if T::NAME == "f32" {
        bytes
            .chunks_exact(4)
            .map(|c| T::from_f64(f32::from_le_bytes(c.try_into().expect("4 bytes")) as f64))
            .collect()
    } else {
        bytes
            .chunks_exact(8)
            .map(|c| T::from_f64(f64::from_le_bytes(c.try_into().expect("8 bytes"))))
            .collect()
    }
}

/// The batch's mean gradient on every rank: Σ_s g_s over the B = ranks × `local.len()` scenes in scene order
/// (rank r holds scenes r·b .. (r+1)·b), added left to right, then divided by B (exact for B = 1). Built from an
/// all-to-all (rank j receives part j of every scene's gradient and sums it in that order) and an all-gather of
/// the parts, so the sum is the same at every rank count.
pub fn ordered_mean<T: Float>(comm: &dyn Collective, local: &[Vec<T>], len: usize) -> Vec<T> {
    let (n, b) = (comm.size(), local.len());
    let to: Vec<Vec<u8>> = (0..n)
        .map(|j| {
            let mut buf = Vec::new();
            for g in local {
                encode(&g[segment(len, n, j)], &mut buf);
            }
            buf
        })
        .collect();
    let received = comm.all_to_all(to);
    let part = segment(len, n, comm.rank()).len();
    let mut acc: Option<Vec<T>> = None;
    for from in &received {
        let values = decode::<T>(from);
        for g in values.chunks_exact(part.max(1)).take(b) {
            match &mut acc {
                None => acc = Some(g.to_vec()),
                Some(a) => a.iter_mut().zip(g).for_each(|(a, &x)| *a += x),
            }
        }
    }
    // x / 1 is x exactly, so one scene's gradient passes unchanged
    let mut mine = acc.unwrap_or_default();
    let d = T::from_usize(n * b);
    mine.iter_mut().for_each(|x| *x /= d);
    let mut bytes = Vec::new();
    encode(&mine, &mut bytes);
    comm.all_gather(&bytes)
        .iter()
        .flat_map(|p| decode::<T>(p))
        .collect()
}

/// What one scene's pass tells the others: its loss terms, BN statistics, which parameters got a gradient, or
/// why it failed. Floats travel as their bits.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct SceneRecord {
    scene: String,
    losses: Vec<(String, u64)>,
    bn: Vec<(String, Vec<u64>, Vec<u64>, usize)>,
    present: Vec<bool>,
    error: Option<String>,
}

fn bits(xs: &[f64]) -> Vec<u64> {
    xs.iter().map(|x| x.to_bits()).collect()
}

fn floats(xs: &[u64]) -> Vec<f64> {
    xs.iter().map(|&x| f64::from_bits(x)).collect()
}

impl SceneRecord {
    fn bn_stats(&self) -> Vec<(String, BatchStats)> {
        self.bn
            .iter()
            .map(|(n, m, v, c)| {
                (
                    n.clone(),
                    BatchStats {
                        mean: floats(m),
                        var: floats(v),
                        count: *c,
                    },
                )
            })
            .collect()
    }
}

/// Every rank's records, in scene order.
fn gather_records(comm: &dyn Collective, local: &[SceneRecord]) -> Vec<SceneRecord> {
    let mine = serde_json::to_vec(local).expect("records serialise");
    comm.all_gather(&mine)
        .iter()
        .flat_map(|b| serde_json::from_slice::<Vec<SceneRecord>>(b).expect("records from a rank"))
        .collect()
}

/// One scene's forward and backward pass at (0-based step) `step`: its record and its flat gradient.
fn scene_pass<T: Float>(
    det: &Detector,
    store: &ParamStore<T>,
    layout: &GradLayout,
    batch: &ViewBatch,
    step: u64,
) -> (SceneRecord, Vec<T>) {
    let ctx = Ctx::new(store, true).at_step(step);
    let out = det.forward(&ctx, batch);
    let losses: Vec<(String, f64)> = out
        .losses
        .iter()
        .map(|(n, l)| (n.clone(), l.item().as_f64()))
        .collect();
    let error = losses
        .iter()
        .find(|(_, v)| !v.is_finite())
        .map(|(name, v)| format!("loss {name} is {v} (scene {})", batch.scene));
    if error.is_none() {
        out.total_loss().backward();
    }
    drop(out);
    let (flat, present) = layout.gather(store);
    store.zero_grad();
    let bn = ctx
        .bn_stats
        .into_inner()
        .into_iter()
        .map(|(n, st)| (n, bits(&st.mean), bits(&st.var), st.count))
        .collect();
    let losses = losses.into_iter().map(|(n, v)| (n, v.to_bits())).collect();
    let record = SceneRecord {
        scene: batch.scene.clone(),
        losses,
        bn,
        present,
        error,
    };
    (record, flat)
}

/// The loss terms' means over the scenes that have them, in first-seen order.
fn mean_losses(records: &[SceneRecord]) -> Vec<(String, f64)> {
    let mut sums: Vec<(String, f64, usize)> = Vec::new();
    for (name, v) in records.iter().flat_map(|r| &r.losses) {
        let v = f64::from_bits(*v);
        match sums.iter_mut().find(|s| &s.0 == name) {
            Some(s) => {
                s.1 += v;
                s.2 += 1;
            }
            None => sums.push((name.clone(), v, 1)),
        }
    }
    sums.into_iter()
        .map(|(n, s, c)| (n, s / c as f64))
        .collect()
}

/// One optimiser step over this rank's scenes `local` of a batch that the ranks of `comm` share equally, at
/// (0-based step, learning rate) `at`: per-scene passes, the ordered mean gradient, BN updates in scene order,
/// gradient-norm clipping (`grad_clip` ≤ 0: measured only), AdamW. Returns the mean loss terms and the
/// gradient norm before clipping. A non-finite loss on any rank is an error on every rank before anything is
/// updated.
pub fn step<T: Float>(
    det: &Detector,
    store: &mut ParamStore<T>,
    opt: &mut AdamW<T>,
    comm: &dyn Collective,
    local: &[ViewBatch],
    at: (u64, f64),
    grad_clip: f64,
) -> Result<(Vec<(String, f64)>, f64)> {
    let (step, lr) = at;
    let layout = GradLayout::of(store);
    let (records, grads): (Vec<SceneRecord>, Vec<Vec<T>>) = local
        .iter()
        .map(|b| scene_pass(det, store, &layout, b, step))
        .unzip();
    let records = gather_records(comm, &records);
    if let Some(e) = records.iter().find_map(|r| r.error.clone()) {
        return Err(Error::msg(e));
    }
    let mean = ordered_mean(comm, &grads, layout.len);
    drop(grads);
    let present: Vec<bool> = (0..records[0].present.len())
        .map(|i| records.iter().any(|r| r.present[i]))
        .collect();
    layout.scatter(store, &mean, &present);
    for r in &records {
        apply_running_stats(store, &r.bn_stats())?;
    }
    let limit = if grad_clip > 0.0 {
        grad_clip
    } else {
        f64::INFINITY
    };
    let grad_norm = clip_grad_norm(store, limit);
    opt.step(store, lr);
    store.zero_grad();
    Ok((mean_losses(&records), grad_norm))
}
