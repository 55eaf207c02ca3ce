//! The predefined rows of `go-n3rdet ablate` (docs/decisions.md, "Ablation rows", "NeRF couplings"): each a
//! name, what it reproduces or isolates, and its switches on the base config.

use crate::config::{
    Config, DensityActivation, Fusion, PeomEncoding, PeomPool, RenderFrom, Sampler,
};
use crate::error::{Error, Result};

/// A predefined row: a name, what it is, and its switches applied to the base config.
pub struct Row {
    /// Name on the command line.
    pub name: &'static str,
    /// The paper's row it reproduces or the part it isolates.
    pub about: &'static str,
    pub(super) apply: fn(&mut Config) -> Result<()>,
}

pub(super) fn nerf(c: &mut Config) -> Result<&mut crate::config::NerfConfig> {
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

/// The paper's couplings of the NeRF branch (docs/decisions.md, "NeRF couplings"), whatever the base sets, so
/// that a row means the same on every base: NeRF gradient into PEOM's offsets, no gate warm-up, the zero density
/// bias, ReLU opacity, no depth floor. The coupling rows then change one or more of them.
fn literal_couplings(n: &mut crate::config::NerfConfig) {
    n.offset_gradient = true;
    n.gate_warmup_steps = 0;
    n.density_bias_init = 0.0;
    n.opacity_activation = DensityActivation::Relu;
    n.depth_weight_floor = 0.0;
}

/// NeRF branch rendering its uniform samples only (NeRF-Det), no OOM.
fn nerf_uniform(c: &mut Config) -> Result<()> {
    let n = nerf(c)?;
    literal_couplings(n);
    n.sampler = Sampler::Uniform;
    n.oom = false;
    Ok(())
}

/// The NeRF branch with DIS; `oom` as given.
fn nerf_dis(c: &mut Config, oom: bool) -> Result<()> {
    let n = nerf(c)?;
    literal_couplings(n);
    n.sampler = Sampler::Dis;
    n.oom = oom;
    Ok(())
}

/// The full method: PEOM + DIS + OOM.
fn full(c: &mut Config) -> Result<()> {
    peom(c);
    nerf_dis(c, true)
}

/// The reference's couplings and the fixes of the absorbing states, as one set
/// (docs/decisions.md, "NeRF couplings"): no NeRF gradient into PEOM's offsets, the gate opened over the first
/// 100 steps, the voxel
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
