//! `go-n3rdet ablate`: the paper's ablations (Tables 3–5) measured on held-out synthetic rooms. One data set is
//! generated, every row (a `--base` preset with the row's switches) is trained for exactly `--steps` steps with
//! each seed, every run is evaluated on the held-out split, and the table (mean ± std over seeds, the per-seed
//! values, NeRF PSNR, seconds per step, the delta to the first row) and a bar chart are written. Interrupted, it
//! resumes: finished runs are read back, an unfinished one continues from its newest checkpoint.
//!
//! Layout of `--out`: `ablate.json` (the options, checked on resume), `data/` (the rooms), `runs/<row>/seed<k>/`
//! (a `train` run directory plus `result.json` once evaluated), `table.md`, `table.json`, `ablation.png`.
//! Rows and their meaning: `docs/decisions.md`, "Ablation rows".

use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::config::{
    Config, DensityActivation, Fusion, PeomEncoding, PeomPool, RenderFrom, Sampler,
};
use crate::data::synth::{SynthOptions, generate};
use crate::data::{Layout, Scene};
use crate::error::{Error, Result};
use crate::eval::detect::{predict_scenes, render_scenes, render_scores, score};
use crate::model::detector::Detector;
use crate::train::trainer::{Event, Length, TrainOptions, load_split, train};
use crate::viz::Canvas;

/// What to run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AblateOptions {
    /// Output folder.
    pub out: PathBuf,
    /// Row names (see [`ROWS`]), the first is the reference for the deltas.
    pub rows: Vec<String>,
    /// Seeds per row (0, 1, ...): initialisation, scene order, views and origin shifts.
    pub seeds: usize,
    /// Training steps of every run.
    pub steps: u64,
    /// Rooms to generate; the held-out split gets 20% of them.
    pub scenes: usize,
    /// Views per room.
    pub views: usize,
    /// The preset (or TOML file) every row starts from.
    pub base: String,
    /// Seed of the generated rooms.
    pub data_seed: u64,
    /// Steps of detector-only pretraining on other rooms (docs/decisions.md, "Protocols"); 0 trains every
    /// row from scratch at the base's rates. With N > 0 every row starts from that checkpoint (by name) and
    /// fine-tunes at the reference's rates.
    #[serde(default)]
    pub pretrain_steps: u64,
}

impl Default for AblateOptions {
    fn default() -> Self {
        Self {
            out: PathBuf::from("ablate-out"),
            rows: ["naive", "nerf-det", "peom-dis", "full"]
                .map(String::from)
                .to_vec(),
            seeds: 3,
            steps: 700,
            scenes: 60,
            views: 40,
            base: "small".into(),
            data_seed: 0,
            pretrain_steps: 0,
        }
    }
}

/// A predefined row: a name, what it is, and its switches applied to the base config.
pub struct Row {
    /// Name on the command line.
    pub name: &'static str,
    /// The paper's row it reproduces or the part it isolates.
    pub about: &'static str,
    apply: fn(&mut Config) -> Result<()>,
}

fn nerf(c: &mut Config) -> Result<&mut crate::config::NerfConfig> {
    let name = c.name.clone();
    c.nerf.as_mut().ok_or_else(|| {
        Error::msg(format!(
            "ablate: this row needs the NeRF branch, but the base '{name}' has no [nerf] section"
        ))
    })
}

fn no_nerf(c: &mut Config) {
    c.nerf = None;
}

fn mean_fusion(c: &mut Config) {
    c.volume.fusion = Fusion::Mean;
}

fn peom(c: &mut Config) {
    c.volume.fusion = Fusion::Peom;
}

/// NeRF branch rendering its uniform samples only (NeRF-Det), no OOM.
fn nerf_uniform(c: &mut Config) -> Result<()> {
    let n = nerf(c)?;
    n.sampler = Sampler::Uniform;
    n.oom = false;
    Ok(())
}

/// The NeRF branch with DIS; `oom` as given.
fn nerf_dis(c: &mut Config, oom: bool) -> Result<()> {
    let n = nerf(c)?;
    n.sampler = Sampler::Dis;
    n.oom = oom;
    Ok(())
}

/// The full method: PEOM + DIS + OOM.
fn full(c: &mut Config) -> Result<()> {
    peom(c);
    nerf_dis(c, true)
}

/// The reference's couplings and the fixes of the absorbing states, as one set (docs/decisions.md, "NeRF
/// couplings"): no NeRF gradient into PEOM's offsets, the gate opened over the first 100 steps, the voxel
/// opacity through softplus and the depth's Σ w floored at 0.1.
fn stable(c: &mut Config) -> Result<()> {
    let n = nerf(c)?;
    n.offset_gradient = false;
    n.gate_warmup_steps = GATE_WARMUP;
    n.opacity_activation = DensityActivation::Softplus;
    n.depth_weight_floor = DEPTH_FLOOR;
    Ok(())
}

/// Steps of the gate warm-up in the `*-gate-warmup` and `*-stable` rows.
pub const GATE_WARMUP: u64 = 100;
/// The density bias of `full-gate-bias`: α ≈ 1 − e⁻² ≈ 0.86 where the layer's input term is small.
pub const GATE_BIAS: f64 = 2.0;
/// The depth floor of `full-softplus` and the `*-stable` rows.
pub const DEPTH_FLOOR: f64 = 0.1;

/// Table 5 rows keep the rendered samples per ray at the base's n_uniform + n_importance (S) unless scaled.
fn samples(c: &Config) -> Result<usize> {
    let n = c
        .nerf
        .as_ref()
        .ok_or_else(|| Error::msg("ablate: Table 5 rows need a base with a [nerf] section"))?;
    Ok(match n.sampler {
        Sampler::Dis if n.render_from == RenderFrom::Union => n.n_uniform + n.n_importance,
        Sampler::Dis => n.n_importance,
        Sampler::Uniform => n.n_uniform,
    })
}

fn table5_uniform(c: &mut Config, scale: usize) -> Result<()> {
    let s = samples(c)? * scale;
    full(c)?;
    let n = nerf(c)?;
    n.sampler = Sampler::Uniform;
    n.n_uniform = s;
    Ok(())
}

fn table5_importance(c: &mut Config, scale: usize) -> Result<()> {
    let s = samples(c)? * scale;
    full(c)?;
    let n = nerf(c)?;
    n.render_from = RenderFrom::Importance;
    n.n_uniform = s;
    n.n_importance = s;
    Ok(())
}

/// The predefined rows (the README's Table 3–5 mapping; `docs/decisions.md`, "Ablation rows").
pub const ROWS: &[Row] = &[
    Row {
        name: "naive",
        about: "Table 3 Naive: mean fusion, no NeRF branch (ImVoxelNet)",
        apply: |c| {
            mean_fusion(c);
            no_nerf(c);
            Ok(())
        },
    },
    Row {
        name: "peom",
        about: "Table 3 + PEOM, no NeRF branch",
        apply: |c| {
            peom(c);
            no_nerf(c);
            Ok(())
        },
    },
    Row {
        name: "nerf-det",
        about: "NeRF-Det: mean fusion + NeRF branch with uniform samples, no OOM",
        apply: |c| {
            mean_fusion(c);
            nerf_uniform(c)
        },
    },
    Row {
        name: "dis",
        about: "Table 3 + DIS: mean fusion + NeRF branch with DIS, no OOM",
        apply: |c| {
            mean_fusion(c);
            nerf_dis(c, false)
        },
    },
    Row {
        name: "oom",
        about: "Table 3 + OOM: mean fusion + NeRF branch with uniform samples and OOM",
        apply: |c| {
            mean_fusion(c);
            nerf_uniform(c)?;
            nerf(c)?.oom = true;
            Ok(())
        },
    },
    Row {
        name: "peom-nerf",
        about: "PEOM + NeRF branch with uniform samples, no OOM",
        apply: |c| {
            peom(c);
            nerf_uniform(c)
        },
    },
    Row {
        name: "peom-dis",
        about: "Table 3 + PEOM + DIS, no OOM",
        apply: |c| {
            peom(c);
            nerf_dis(c, false)
        },
    },
    Row {
        name: "full",
        about: "Table 3 + PEOM + DIS + OOM (GO-N3RDet)",
        apply: full,
    },
    Row {
        name: "full-no-opacity",
        about: "Table 4: the full method without opacity scaling of the volume",
        apply: |c| {
            full(c)?;
            nerf(c)?.opacity_scaling = false;
            Ok(())
        },
    },
    Row {
        name: "full-no-depth",
        about: "Table 1 without *: the full method without the depth loss L_d",
        apply: |c| {
            full(c)?;
            nerf(c)?.depth_loss = false;
            Ok(())
        },
    },
    Row {
        name: "full-detach",
        about: "the full method, the NeRF branch's gradient into the backbone stopped",
        apply: |c| {
            full(c)?;
            nerf(c)?.detach_features = true;
            Ok(())
        },
    },
    Row {
        name: "nerf-det-detach",
        about: "NeRF-Det, the NeRF branch's gradient into the backbone stopped",
        apply: |c| {
            mean_fusion(c);
            nerf_uniform(c)?;
            nerf(c)?.detach_features = true;
            Ok(())
        },
    },
    Row {
        name: "nerf-det-detach-no-opacity",
        about: "control: NeRF-Det with its losses detached from the backbone and no gate; equals naive but for \
                the global clipping",
        apply: |c| {
            mean_fusion(c);
            nerf_uniform(c)?;
            let n = nerf(c)?;
            n.detach_features = true;
            n.opacity_scaling = false;
            Ok(())
        },
    },
    Row {
        name: "full-no-offset-grad",
        about: "the full method, the NeRF losses kept out of PEOM's offsets (the released code's coupling)",
        apply: |c| {
            full(c)?;
            nerf(c)?.offset_gradient = false;
            Ok(())
        },
    },
    Row {
        name: "full-gate-warmup",
        about: "the full method, the opacity gate blended from 1 to α over the first 100 steps",
        apply: |c| {
            full(c)?;
            nerf(c)?.gate_warmup_steps = GATE_WARMUP;
            Ok(())
        },
    },
    Row {
        name: "full-gate-bias",
        about: "the full method, the density bias started at 2 (gate about 0.86 open at step 0)",
        apply: |c| {
            full(c)?;
            nerf(c)?.density_bias_init = GATE_BIAS;
            Ok(())
        },
    },
    Row {
        name: "full-softplus",
        about: "the full method, voxel opacity through softplus (no absorbing state) and the depth's Σw \
                floored at 0.1",
        apply: |c| {
            full(c)?;
            let n = nerf(c)?;
            n.opacity_activation = DensityActivation::Softplus;
            n.depth_weight_floor = DEPTH_FLOOR;
            Ok(())
        },
    },
    Row {
        name: "full-stable",
        about: "the full method with no offset gradient, the gate warm-up, softplus opacity and the depth floor",
        apply: |c| {
            full(c)?;
            stable(c)
        },
    },
    Row {
        name: "nerf-det-stable",
        about: "NeRF-Det with the gate warm-up, softplus opacity and the depth floor",
        apply: |c| {
            mean_fusion(c);
            nerf_uniform(c)?;
            stable(c)
        },
    },
    Row {
        name: "nerf-det-no-pe",
        about: "NeRF-Det with the NeRF MLP's position encoding off (pos_freqs = 0: raw position + features)",
        apply: |c| {
            mean_fusion(c);
            nerf_uniform(c)?;
            nerf(c)?.pos_freqs = 0;
            Ok(())
        },
    },
    Row {
        name: "nerf-det-no-opacity",
        about: "NeRF-Det without opacity scaling of the volume",
        apply: |c| {
            mean_fusion(c);
            nerf_uniform(c)?;
            nerf(c)?.opacity_scaling = false;
            Ok(())
        },
    },
    Row {
        name: "full-no-pe",
        about: "the full method with the NeRF MLP's position encoding off (pos_freqs = 0)",
        apply: |c| {
            full(c)?;
            nerf(c)?.pos_freqs = 0;
            Ok(())
        },
    },
    Row {
        name: "peom-mean-pool",
        about: "PEOM part: mean instead of max over views (no NeRF branch)",
        apply: |c| {
            peom(c);
            no_nerf(c);
            c.volume.peom_pool = PeomPool::Mean;
            Ok(())
        },
    },
    Row {
        name: "peom-no-encoder",
        about: "PEOM part: without Enc(PE(p_s)) (no NeRF branch)",
        apply: |c| {
            peom(c);
            no_nerf(c);
            c.volume.peom_encoding = PeomEncoding::Off;
            Ok(())
        },
    },
    Row {
        name: "peom-relative",
        about: "PEOM part: positions encoded relative to the grid / voxel, not in world metres (no NeRF branch)",
        apply: |c| {
            peom(c);
            no_nerf(c);
            c.volume.peom_encoding = PeomEncoding::Relative;
            Ok(())
        },
    },
    Row {
        name: "peom-zero-offsets",
        about: "PEOM part: offsets frozen at zero (no NeRF branch)",
        apply: |c| {
            peom(c);
            no_nerf(c);
            c.volume.peom_offsets = false;
            Ok(())
        },
    },
    Row {
        name: "full-relative",
        about: "the full method with PEOM's relative position encoding",
        apply: |c| {
            full(c)?;
            c.volume.peom_encoding = PeomEncoding::Relative;
            Ok(())
        },
    },
    Row {
        name: "t5-uniform",
        about: "Table 5 Us S: the full method rendering S uniform samples",
        apply: |c| table5_uniform(c, 1),
    },
    Row {
        name: "t5-uniform-2x",
        about: "Table 5 Us 2S",
        apply: |c| table5_uniform(c, 2),
    },
    Row {
        name: "t5-importance",
        about: "Table 5 DIS S: S uniform samples drive S DIS samples, which alone are rendered",
        apply: |c| table5_importance(c, 1),
    },
    Row {
        name: "t5-importance-2x",
        about: "Table 5 DIS 2S",
        apply: |c| table5_importance(c, 2),
    },
    Row {
        name: "t5-union",
        about: "Table 5 Us S/2 + DIS S/2: the union is rendered (the base's own sampling when it is a union)",
        apply: |c| {
            let s = samples(c)?;
            full(c)?;
            let n = nerf(c)?;
            n.render_from = RenderFrom::Union;
            n.n_uniform = s.div_ceil(2);
            n.n_importance = s / 2;
            Ok(())
        },
    },
];

/// The config of row `name` on `base`.
pub fn row_config(base: &Config, name: &str) -> Result<Config> {
    let row = ROWS.iter().find(|r| r.name == name).ok_or_else(|| {
        let names: Vec<&str> = ROWS.iter().map(|r| r.name).collect();
        Error::msg(format!(
            "ablate: unknown row '{name}' (rows: {})",
            names.join(", ")
        ))
    })?;
    let mut c = base.clone();
    (row.apply)(&mut c)?;
    c.name = format!("{}+{name}", base.name);
    c.validate()
        .map_err(|e| Error::msg(format!("row {name}: {e}")))?;
    Ok(c)
}

/// One evaluated run.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunResult {
    /// Row.
    pub row: String,
    /// Seed.
    pub seed: u64,
    /// Steps trained.
    pub steps: u64,
    /// mAP@0.25, mAP@0.5 on the held-out rooms.
    pub map: [f64; 2],
    /// mAR@0.25, mAR@0.5.
    pub mar: [f64; 2],
    /// Mean novel-view PSNR (dB), with a NeRF branch.
    pub psnr: Option<f64>,
    /// Median seconds per training step (from the run's log).
    pub seconds_per_step: f64,
    /// PEOM offsets after training on the first held-out room: mean |Δ| and its 50th / 95th percentiles in
    /// feature pixels, over the voxels' valid views.
    pub offsets: Option<[f64; 3]>,
    /// NeRF voxel opacity after training on the first held-out room: mean α and the share of α < 0.05 over
    /// the voxels some view sees.
    #[serde(default)]
    pub opacity: Option<[f64; 2]>,
    /// The gate that scaled the volume at step 0 (after `--init`, with the warm-up) on the first held-out room:
    /// its mean and the share below 0.05 over the voxels some view sees.
    #[serde(default)]
    pub gate_step0: Option<[f64; 2]>,
}

/// Aggregated row of the table.
#[derive(Clone, Debug, Serialize)]
pub struct RowSummary {
    /// Row name.
    pub row: String,
    /// What it is.
    pub about: String,
    /// Mean and sample standard deviation of mAP@0.25 over seeds.
    pub map25: [f64; 2],
    /// Mean and sample standard deviation of mAP@0.5.
    pub map50: [f64; 2],
    /// Per-seed mAP@0.25.
    pub seeds_map25: Vec<f64>,
    /// Per-seed mAP@0.5.
    pub seeds_map50: Vec<f64>,
    /// Mean PSNR over seeds.
    pub psnr: Option<f64>,
    /// Mean seconds per step.
    pub seconds_per_step: f64,
    /// Mean difference to the first row (mAP@0.25, mAP@0.5).
    pub delta: [f64; 2],
    /// Mean PEOM offset statistics over seeds (mean |Δ|, median, 95th percentile), feature pixels.
    pub offsets: Option<[f64; 3]>,
    /// Mean voxel-opacity statistics over seeds (mean α, share below 0.05).
    pub opacity: Option<[f64; 2]>,
    /// Per seed, the gate at step 0 (mean, share below 0.05).
    pub gate_step0: Vec<[f64; 2]>,
}

/// Progress reported to the caller.
pub enum AblateEvent<'a> {
    /// A phase (data generation, speed measurement).
    Phase(&'a str),
    /// The plan: runs to do (of all), and the estimated seconds for them.
    Plan {
        /// Runs still to train or evaluate.
        todo: usize,
        /// All runs.
        total: usize,
        /// Estimated seconds.
        seconds: f64,
    },
    /// Run `index` (0-based, of `total`) of row `row` with seed `seed` starts.
    Run {
        /// Row.
        row: &'a str,
        /// Seed.
        seed: u64,
        /// Index among all runs.
        index: usize,
        /// All runs.
        total: usize,
    },
    /// A training event of the current run.
    Train(Event<'a>),
    /// A run is evaluated.
    Done(&'a RunResult),
}

/// Mean and sample standard deviation (0 for one value).
pub fn mean_std(xs: &[f64]) -> [f64; 2] {
    let n = xs.len() as f64;
    if xs.is_empty() {
        return [f64::NAN, f64::NAN];
    }
    let m = xs.iter().sum::<f64>() / n;
    let var = if xs.len() > 1 {
        xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    [m, var.sqrt()]
}

fn read_json<D: for<'de> Deserialize<'de>>(path: &Path) -> Result<D> {
    let text =
        std::fs::read_to_string(path).map_err(|e| Error::at(path, format!("cannot read: {e}")))?;
    serde_json::from_str(&text).map_err(|e| Error::at(path, format!("not valid: {e}")))
}

fn write_json<S: Serialize>(path: &Path, v: &S) -> Result<()> {
    let text = serde_json::to_string_pretty(v).expect("serialises");
    crate::data::io::write_atomic(path, text.as_bytes())
}

/// Median of the per-step seconds in a run's `log.jsonl`.
fn median_step_seconds(run: &Path) -> Result<f64> {
    let path = run.join("log.jsonl");
    let text = std::fs::read_to_string(&path)
        .map_err(|e| Error::at(&path, format!("cannot read: {e}")))?;
    let mut s: Vec<f64> = text
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|v| v["seconds"].as_f64())
        .collect();
    if s.is_empty() {
        return Ok(f64::NAN);
    }
    s.sort_by(f64::total_cmp);
    Ok(s[s.len() / 2])
}

/// What a trained model's volume looks like on one scene: the PEOM offsets (mean |Δ|, median and 95th
/// percentile in feature pixels over the (view, voxel) pairs that contribute) and the NeRF voxel opacity
/// (mean α and the share of α below 0.05 over the voxels some view sees).
type VolumeStats = (Option<[f64; 3]>, Option<[f64; 2]>);

/// [`VolumeStats`] of a model on `scene` (test-time pipeline, no gradient); the opacity is the gate at training
/// step `step` ([`crate::model::nerf::NerfBranch::gate`]), α itself for `None`.
fn volume_stats(
    det: &Detector,
    store: &crate::nn::ParamStore<f32>,
    scene: &Arc<Scene>,
    step: Option<u64>,
) -> Result<VolumeStats> {
    let batch = crate::data::pipeline::prepare(
        scene,
        &crate::eval::detect::test_pipeline(&det.cfg),
        crate::eval::detect::test_seed(0),
        false,
    )?;
    let ctx = crate::nn::Ctx::new(store, false);
    crate::autograd::no_grad(|| {
        let feat = det.features(&ctx, &batch);
        let vol = det.volume(&ctx, &feat, &batch);
        let offsets = vol.offsets.as_ref().map(|off| {
            let d = off.to_f64_vec();
            let mut mags: Vec<f64> = (0..vol.valid.len())
                .filter(|&i| vol.valid[i])
                .map(|i| d[2 * i].hypot(d[2 * i + 1]))
                .collect();
            if mags.is_empty() {
                return [0.0; 3];
            }
            mags.sort_by(f64::total_cmp);
            let q = |p: f64| mags[((mags.len() - 1) as f64 * p).round() as usize];
            [
                mags.iter().sum::<f64>() / mags.len() as f64,
                q(0.5),
                q(0.95),
            ]
        });
        let opacity = det.nerf.as_ref().map(|nb| {
            let maps = nb.source_maps(&ctx, &feat, &batch);
            let alpha = nb.voxel_opacity(&ctx, &maps, &vol, &batch).opacity;
            let a = nb.gate(&alpha, step).to_f64_vec();
            let seen: Vec<f64> = (0..a.len())
                .filter(|&j| vol.count[j] > 0)
                .map(|j| a[j])
                .collect();
            let n = seen.len().max(1) as f64;
            [
                seen.iter().sum::<f64>() / n,
                seen.iter().filter(|&&x| x < 0.05).count() as f64 / n,
            ]
        });
        Ok((offsets, opacity))
    })
}

/// The gate at step 0 of a run (its seeded init, then `init` loaded by name) on `scene`: (mean, share < 0.05).
fn gate_at_start(
    cfg: &Config,
    seed: u64,
    init: Option<&Path>,
    scene: &Arc<Scene>,
) -> Result<Option<[f64; 2]>> {
    let (det, mut store) = Detector::new::<f32>(cfg, seed);
    if let Some(p) = init {
        crate::nn::weights::load_by_name(&mut store, p)?;
    }
    Ok(volume_stats(&det, &store, scene, Some(0))?.1)
}

/// Evaluates a trained run on the held-out rooms.
fn evaluate_run(
    ckpt: &Path,
    run: &Path,
    row: &str,
    seed: u64,
    steps: u64,
    val: &[Arc<Scene>],
) -> Result<RunResult> {
    let ck = crate::train::checkpoint::load::<f32>(ckpt)?;
    let (det, _) = Detector::new::<f32>(&ck.config, 0);
    let (offsets, opacity) = volume_stats(&det, &ck.store, &val[0], None)?;
    let preds = predict_scenes(&det, &ck.store, val, &mut |_, _| {})?;
    let r = score(&preds, val);
    let psnr = if det.nerf.is_some() {
        let views = render_scenes(&det, &ck.store, &val[..val.len().min(2)])?;
        render_scores(&views).map(|p| p.0)
    } else {
        None
    };
    Ok(RunResult {
        row: row.into(),
        seed,
        steps,
        map: [r.map[0], r.map[1]],
        mar: [r.mar[0], r.mar[1]],
        psnr,
        seconds_per_step: median_step_seconds(run)?,
        offsets,
        opacity,
        gate_step0: None,
    })
}

/// The data seed of the pretraining rooms (docs/decisions.md, "Protocols"): derived from, and never equal to, the
/// seed of the rooms the rows are trained and evaluated on.
pub fn pretrain_data_seed(data_seed: u64) -> u64 {
    data_seed ^ 0x7072_6574_7261_696e
}

/// Generates `scenes` rooms of `seed` into `dir` once (train and val splits); a finished set is reused.
fn generate_once(dir: &Path, opts: &AblateOptions, base: &Config, seed: u64) -> Result<()> {
    let done = dir.join("meta_data").join("scannetv2_val.txt");
    if !done.is_file() {
        let _ = std::fs::remove_dir_all(dir);
        let [w, h] = base.data.image_size;
        let synth = SynthOptions {
            scenes: opts.scenes,
            views: opts.views,
            seed,
            width: w,
            height: h,
            layout: Layout::Scannet,
            splits: vec!["train".into(), "val".into()],
        };
        generate(dir, &synth, &|_, _| {})?;
    }
    Ok(())
}

/// The data set: generated once, reused on resume.
fn prepare_data(opts: &AblateOptions, base: &Config) -> Result<(PathBuf, usize, Vec<Arc<Scene>>)> {
    let data = opts.out.join("data");
    generate_once(&data, opts, base, opts.data_seed)?;
    let val = load_split(&data, "val", Layout::Scannet)?;
    let n_train = crate::data::split_scene_ids(&data, "train", Layout::Scannet)?.len();
    Ok((data, n_train, val))
}

/// Stretches the base's epochs and milestones over `steps` steps on `n_train` rooms (`train.repeat` fitted), as
/// the demo does.
fn fit_repeat(cfg: &mut Config, steps: u64, n_train: usize) {
    let per_epoch = (steps as f64 / cfg.train.epochs as f64).max(1.0);
    cfg.train.repeat = ((per_epoch / n_train as f64).round() as usize).max(1);
}

/// Options of one `train` run of the ablation (no validation, a checkpoint every 50 steps, resumed when the
/// folder has one).
fn run_options(
    cfg: Config,
    data: &Path,
    dir: &Path,
    steps: u64,
    seed: u64,
    init: Option<PathBuf>,
) -> TrainOptions {
    TrainOptions {
        config: cfg,
        data: data.to_path_buf(),
        layout: Layout::Scannet,
        out: dir.to_path_buf(),
        length: Length::Steps(steps),
        seed,
        resume: !crate::train::checkpoint::list(&dir.join("checkpoints")).is_empty(),
        checkpoint_every: 50,
        validate: false,
        backbone_weights: None,
        init,
        stop_after: None,
        deadline: None,
        skip_bad_frames: false,
    }
}

/// The pretrained starts (docs/decisions.md, "Protocols"): for each fusion the rows use, the detector without
/// the NeRF branch (`naive` for mean fusion, `peom` for PEOM) trained `pretrain_steps` steps from scratch,
/// seed 0, at the base's rates, on rooms of [`pretrain_data_seed`]. Returns (fusion, checkpoint) pairs; finished
/// pretrainings are reused.
fn pretrain(
    opts: &AblateOptions,
    base: &Config,
    configs: &[Config],
    on_event: &mut dyn FnMut(AblateEvent),
) -> Result<Vec<(Fusion, PathBuf)>> {
    let seed = pretrain_data_seed(opts.data_seed);
    on_event(AblateEvent::Phase(&format!(
        "generating the pretraining rooms (data seed {seed})"
    )));
    let data = opts.out.join("pretrain-data");
    generate_once(&data, opts, base, seed)?;
    let n_train = crate::data::split_scene_ids(&data, "train", Layout::Scannet)?.len();
    let mut out = Vec::new();
    for (fusion, row) in [(Fusion::Mean, "naive"), (Fusion::Peom, "peom")] {
        if !configs.iter().any(|c| c.volume.fusion == fusion) {
            continue;
        }
        let dir = opts.out.join("pretrain").join(row);
        let done = dir.join("pretrained.json");
        if let Ok(p) = read_json::<PathBuf>(&done) {
            out.push((fusion, p));
            continue;
        }
        on_event(AblateEvent::Phase(&format!(
            "pretraining `{row}` for {} steps",
            opts.pretrain_steps
        )));
        let mut cfg = row_config(base, row)?;
        fit_repeat(&mut cfg, opts.pretrain_steps, n_train);
        let topts = run_options(cfg, &data, &dir, opts.pretrain_steps, 0, None);
        let summary = train::<f32>(&topts, &mut |e| on_event(AblateEvent::Train(e)))?;
        write_json(&done, &summary.checkpoint)?;
        out.push((fusion, summary.checkpoint));
    }
    Ok(out)
}

/// Runs (or resumes) an ablation and writes its table and chart. Returns the rows' summaries.
pub fn run(opts: &AblateOptions, on_event: &mut dyn FnMut(AblateEvent)) -> Result<Vec<RowSummary>> {
    if opts.rows.is_empty() || opts.seeds == 0 || opts.steps == 0 {
        return Err(Error::msg(
            "ablate: --rows, --seeds and --steps must not be empty or 0",
        ));
    }
    if opts.scenes < 3 {
        return Err(Error::msg(
            "ablate: --scenes must be at least 3 (train and held-out rooms)",
        ));
    }
    let base = Config::load(&opts.base)?;
    let configs: Vec<Config> = opts
        .rows
        .iter()
        .map(|r| row_config(&base, r))
        .collect::<Result<_>>()?;
    std::fs::create_dir_all(&opts.out)
        .map_err(|e| Error::at(&opts.out, format!("cannot create output folder: {e}")))?;
    // resuming must not mix runs of other options
    let manifest = opts.out.join("ablate.json");
    if manifest.is_file() {
        let old: AblateOptions = read_json(&manifest)?;
        let same_data = old.scenes == opts.scenes
            && old.views == opts.views
            && old.data_seed == opts.data_seed
            && old.base == opts.base
            && old.steps == opts.steps
            && old.pretrain_steps == opts.pretrain_steps;
        if !same_data {
            return Err(Error::at(
                &manifest,
                "this folder holds an ablation with other --scenes, --views, --data-seed, --base, --steps or \
                 --pretrain-steps; choose a new --out",
            ));
        }
    }
    write_json(&manifest, opts)?;

    on_event(AblateEvent::Phase("generating synthetic rooms"));
    let (data, n_train, val) = prepare_data(opts, &base)?;
    let starts = if opts.pretrain_steps > 0 {
        pretrain(opts, &base, &configs, on_event)?
    } else {
        Vec::new()
    };

    let runs: Vec<(usize, u64)> = (0..configs.len())
        .flat_map(|r| (0..opts.seeds as u64).map(move |s| (r, s)))
        .collect();
    let dir_of = |r: usize, s: u64| {
        opts.out
            .join("runs")
            .join(&opts.rows[r])
            .join(format!("seed{s}"))
    };
    let todo: Vec<bool> = runs
        .iter()
        .map(|&(r, s)| !dir_of(r, s).join("result.json").is_file())
        .collect();

    // estimate: one measured step per distinct row still to run, times its steps
    on_event(AblateEvent::Phase(
        "measuring the training speed of each row",
    ));
    let mut est = 0.0;
    for (r, cfg) in configs.iter().enumerate() {
        let left = runs
            .iter()
            .zip(&todo)
            .filter(|((rr, _), t)| *rr == r && **t)
            .count();
        if left > 0 {
            let sps = crate::demo::step_seconds(cfg, &data)?;
            est += left as f64 * (opts.steps as f64 * sps * 1.1 + val.len() as f64 * sps * 2.0);
        }
    }
    on_event(AblateEvent::Plan {
        todo: todo.iter().filter(|t| **t).count(),
        total: runs.len(),
        seconds: est,
    });

    let mut results: Vec<RunResult> = Vec::with_capacity(runs.len());
    for (index, &(r, seed)) in runs.iter().enumerate() {
        let dir = dir_of(r, seed);
        let result_path = dir.join("result.json");
        if !todo[index] {
            results.push(read_json(&result_path)?);
            continue;
        }
        on_event(AblateEvent::Run {
            row: &opts.rows[r],
            seed,
            index,
            total: runs.len(),
        });
        let mut cfg = configs[r].clone();
        fit_repeat(&mut cfg, opts.steps, n_train);
        // the pretrained protocol: the row's fusion's start, fine-tuned at the reference's rates
        let init = starts
            .iter()
            .find(|(f, _)| *f == cfg.volume.fusion)
            .map(|(_, p)| p.clone());
        if init.is_some() {
            cfg.use_finetune_protocol();
        }
        let gate0 = gate_at_start(&cfg, seed, init.as_deref(), &val[0])?;
        let topts = run_options(cfg, &data, &dir, opts.steps, seed, init);
        let summary = train::<f32>(&topts, &mut |e| on_event(AblateEvent::Train(e)))?;
        let mut res = evaluate_run(
            &summary.checkpoint,
            &dir,
            &opts.rows[r],
            seed,
            summary.steps,
            &val,
        )?;
        res.gate_step0 = gate0;
        write_json(&result_path, &res)?;
        on_event(AblateEvent::Done(&res));
        results.push(res);
    }

    let summaries = summarise(&opts.rows, &results);
    let gt: usize = val.iter().map(|s| s.boxes.len()).sum();
    let md = table_markdown(opts, &summaries, val.len(), gt);
    crate::data::io::write_atomic(&opts.out.join("table.md"), md.as_bytes())?;
    write_json(
        &opts.out.join("table.json"),
        &serde_json::json!({
            "options": opts, "held_out_rooms": val.len(), "held_out_boxes": gt,
            "rows": summaries, "runs": results,
        }),
    )?;
    bar_chart(&summaries).save_png(&opts.out.join("ablation.png"))?;
    Ok(summaries)
}

/// The element-wise mean of fixed-size statistics, `None` for none.
fn mean_of<const K: usize>(v: &[[f64; K]]) -> Option<[f64; K]> {
    (!v.is_empty())
        .then(|| std::array::from_fn(|k| v.iter().map(|o| o[k]).sum::<f64>() / v.len() as f64))
}

/// Aggregates the runs per row (in the rows' order).
pub fn summarise(rows: &[String], results: &[RunResult]) -> Vec<RowSummary> {
    let mut out: Vec<RowSummary> = Vec::new();
    for name in rows {
        let rs: Vec<&RunResult> = results.iter().filter(|r| &r.row == name).collect();
        let m25: Vec<f64> = rs.iter().map(|r| r.map[0]).collect();
        let m50: Vec<f64> = rs.iter().map(|r| r.map[1]).collect();
        let psnrs: Vec<f64> = rs.iter().filter_map(|r| r.psnr).collect();
        let offs: Vec<[f64; 3]> = rs.iter().filter_map(|r| r.offsets).collect();
        let ops: Vec<[f64; 2]> = rs.iter().filter_map(|r| r.opacity).collect();
        let about = ROWS.iter().find(|r| r.name == name).map_or("", |r| r.about);
        let map25 = mean_std(&m25);
        let map50 = mean_std(&m50);
        let delta = out.first().map_or([0.0, 0.0], |f| {
            [map25[0] - f.map25[0], map50[0] - f.map50[0]]
        });
        out.push(RowSummary {
            row: name.clone(),
            about: about.into(),
            map25,
            map50,
            seeds_map25: m25,
            seeds_map50: m50,
            psnr: (!psnrs.is_empty()).then(|| mean_std(&psnrs)[0]),
            seconds_per_step: mean_std(&rs.iter().map(|r| r.seconds_per_step).collect::<Vec<_>>())
                [0],
            delta,
            offsets: mean_of(&offs),
            opacity: mean_of(&ops),
            gate_step0: rs.iter().filter_map(|r| r.gate_step0).collect(),
        });
    }
    out
}

fn table_markdown(opts: &AblateOptions, rows: &[RowSummary], n_val: usize, gt: usize) -> String {
    let protocol = if opts.pretrain_steps > 0 {
        format!(
            "Protocol: pretrained start ({} detector-only steps on rooms of data seed {}), fine-tuned at the \
             reference's rates.",
            opts.pretrain_steps,
            pretrain_data_seed(opts.data_seed)
        )
    } else {
        "Protocol: from scratch at the base's rates.".to_string()
    };
    let mut md = format!(
        "# Ablation on held-out synthetic rooms\n\nBase `{}`, {} steps per run, seeds 0..{}, {} rooms ({} views each, \
         data seed {}), {} held out with {} GT boxes. Deltas are to the first row's means. {protocol}\n\n\
         Command: `go-n3rdet ablate --out {} --rows {} --seeds {} --steps {} --scenes {} --views {} --base {} --data-seed {} --pretrain-steps {}`\n\n\
         | row | mAP@0.25 | mAP@0.5 | Δ@0.25 | Δ@0.5 | per-seed @0.25 | per-seed @0.5 | PSNR | s/step | PEOM |Δ| mean / p50 / p95 (px) | α mean / share < 0.05 | gate at step 0, per seed (mean / share < 0.05) |\n\
         |---|---|---|---|---|---|---|---|---|---|---|---|\n",
        opts.base,
        opts.steps,
        opts.seeds - 1,
        opts.scenes,
        opts.views,
        opts.data_seed,
        n_val,
        gt,
        opts.out.display(),
        opts.rows.join(","),
        opts.seeds,
        opts.steps,
        opts.scenes,
        opts.views,
        opts.base,
        opts.data_seed,
        opts.pretrain_steps,
    );
    let list = |v: &[f64]| {
        v.iter()
            .map(|x| format!("{x:.3}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    for r in rows {
        md.push_str(&format!(
            "| {} | {:.3} ± {:.3} | {:.3} ± {:.3} | {:+.3} | {:+.3} | {} | {} | {} | {:.2} | {} | {} | {} |\n",
            r.row,
            r.map25[0],
            r.map25[1],
            r.map50[0],
            r.map50[1],
            r.delta[0],
            r.delta[1],
            list(&r.seeds_map25),
            list(&r.seeds_map50),
            r.psnr.map_or("–".into(), |p| format!("{p:.2}")),
            r.seconds_per_step,
            r.offsets
                .map_or("–".into(), |o| format!("{:.2} / {:.2} / {:.2}", o[0], o[1], o[2])),
            r.opacity
                .map_or("–".into(), |o| format!("{:.3} / {:.2}", o[0], o[1])),
            if r.gate_step0.is_empty() {
                "–".to_string()
            } else {
                r.gate_step0
                    .iter()
                    .map(|g| format!("{:.2} / {:.2}", g[0], g[1]))
                    .collect::<Vec<_>>()
                    .join(", ")
            },
        ));
    }
    md.push_str("\nRows:\n\n");
    for r in rows {
        md.push_str(&format!("- `{}`: {}\n", r.row, r.about));
    }
    md
}

/// Bars of the mean mAP@0.25 (dark) and mAP@0.5 (light) per row with every seed's value as a dot.
pub fn bar_chart(rows: &[RowSummary]) -> Canvas {
    let group = 90i64;
    let (l, t, b) = (60i64, 40i64, 60i64);
    let plot_h = 360i64;
    let w = (l + group * rows.len() as i64 + 40).max(420);
    let h = t + plot_h + b;
    let mut cv = Canvas::new(w as u32, h as u32, [255, 255, 255]);
    let black = [0, 0, 0];
    cv.text(
        l,
        12,
        "held-out mAP@0.25 (dark) and mAP@0.5 (light); dots: seeds",
        black,
        1,
    );
    let y_of = |v: f64| t + plot_h - (v.clamp(0.0, 1.0) * plot_h as f64).round() as i64;
    for k in 0..=5 {
        let v = k as f64 / 5.0;
        let y = y_of(v);
        cv.line(
            l as f64,
            y as f64,
            (w - 20) as f64,
            y as f64,
            [225, 225, 225],
            1,
        );
        cv.text(8, y - 4, &format!("{v:.1}"), black, 1);
    }
    cv.line(l as f64, t as f64, l as f64, (t + plot_h) as f64, black, 1);
    for (i, r) in rows.iter().enumerate() {
        let x0 = l + 10 + group * i as i64;
        for (k, (m, seeds, col)) in [
            (r.map25[0], &r.seeds_map25, [40, 90, 160]),
            (r.map50[0], &r.seeds_map50, [140, 180, 225]),
        ]
        .into_iter()
        .enumerate()
        {
            let bx = x0 + k as i64 * 34;
            if m.is_finite() {
                let y = y_of(m);
                cv.fill_rect(bx, y, 30, t + plot_h - y, col);
            }
            for (j, &s) in seeds.iter().enumerate() {
                let y = y_of(s);
                let cx = bx + 8 + 7 * (j as i64 % 3);
                cv.fill_rect(cx - 2, y - 2, 5, 5, [200, 40, 40]);
            }
        }
        // row name, wrapped on '-' so long names fit under their bars
        for (li, part) in r.row.split_inclusive('-').enumerate() {
            cv.text(x0, t + plot_h + 10 + 12 * li as i64, part, black, 1);
        }
    }
    cv
}
