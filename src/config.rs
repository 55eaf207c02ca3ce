//! Typed configuration read from TOML, and the presets embedded in the binary (`src/presets/*.toml`).
//! Unknown keys and impossible values are errors that name the key.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// The presets: (name, TOML text).
pub const PRESETS: &[(&str, &str)] = &[
    ("tiny", include_str!("presets/tiny.toml")),
    ("small", include_str!("presets/small.toml")),
    (
        "imvoxelnet-r50",
        include_str!("presets/imvoxelnet-r50.toml"),
    ),
    ("nerf-det-r50", include_str!("presets/nerf-det-r50.toml")),
    ("go-n3rdet-r50", include_str!("presets/go-n3rdet-r50.toml")),
    (
        "go-n3rdet-r101",
        include_str!("presets/go-n3rdet-r101.toml"),
    ),
];

/// Image backbone (ResNet).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BackboneConfig {
    /// 18, 34, 50 or 101.
    pub depth: usize,
    /// Channel multiplier (1.0 = torchvision widths).
    pub width: f64,
    /// Frozen stages with mmdet's meaning (`docs/reference.md`, "Backbone"): -1 = nothing, 0 = the stem
    /// (conv1 + bn1), N = the stem and layers 1..N (the reference: 1). Frozen stages get no gradient and keep
    /// their BN in eval mode.
    pub frozen_stages: i64,
    /// Every BN in eval mode with frozen affine (the reference, for ImageNet-initialised backbones); `false`
    /// trains the BN of unfrozen stages with batch statistics over the views (training from scratch).
    #[serde(default = "default_true")]
    pub norm_eval: bool,
    /// Per-view recomputation in training (docs/decisions.md, "Memory and time at paper scale"): the backbone and
    /// FPN run without keeping activations
    /// to build the volume, and each view is recomputed on its own in backward, so the graph holds one view's
    /// activations instead of all of them (about a third more backbone compute). Needs `norm_eval = true`.
    #[serde(default)]
    pub recompute: bool,
}

fn default_true() -> bool {
    true
}

/// 2D neck (FPN).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FpnConfig {
    /// Output channels (256).
    pub out_channels: usize,
}

/// How views are fused into the voxel volume (docs/decisions.md, "PEOM in the released code").
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Fusion {
    /// Nearest pixel, masked mean (NeRF-Det / ImVoxelNet baseline).
    Mean,
    /// PEOM: learned offsets, bilinear sampling, max fusion, position selection and encoding.
    Peom,
}

/// Voxel volume.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VolumeConfig {
    /// Grid size (40, 40, 16).
    pub n_voxels: [usize; 3],
    /// Voxel size in metres (0.16, 0.16, 0.2).
    pub voxel_size: [f64; 3],
    /// Fusion.
    pub fusion: Fusion,
    /// PEOM maximum offset m in feature pixels (5).
    pub max_offset: f64,
    /// PEOM offset-MLP hidden width (32).
    pub offset_hidden: usize,
    /// PEOM pooling over the valid views: `max` (Eq. 7, the paper) or `mean` (an ablation).
    #[serde(default)]
    pub peom_pool: PeomPool,
    /// In which frame PEOM encodes positions (Eq. 4's PE(p) and Eq. 9's Enc(PE(p_s))); see
    /// `docs/decisions.md`, "PEOM position frame".
    #[serde(default)]
    pub peom_encoding: PeomEncoding,
    /// Learn the PEOM offsets (Eq. 4); `false` keeps them at zero (an ablation: bilinear max fusion with the
    /// position encoding of the plain projection).
    #[serde(default = "default_true")]
    pub peom_offsets: bool,
}

/// PEOM's pooling over views (Eq. 7).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PeomPool {
    /// Channel-wise max over the valid views (the paper).
    #[default]
    Max,
    /// Mean over the valid views of the bilinear samples at the adjusted pixels.
    Mean,
}

/// The frame of PEOM's position encodings.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PeomEncoding {
    /// Absolute scene coordinates in metres for both PE(p) and PE(p_s) (our first reading of the paper).
    #[default]
    World,
    /// Translation-invariant: the offset MLP gets PE of p relative to the grid origin and the encoder gets PE of
    /// the displacement p_s − p, both in voxel units.
    Relative,
    /// No position encoder (Eq. 9 dropped: V_encoded = V_pooled); the offset MLP gets PE(p) as in `relative`.
    Off,
}

/// 3D neck.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NeckConfig {
    /// Output channels of every level (128).
    pub out_channels: usize,
}

/// Detection head.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HeadConfig {
    /// Number of classes (18).
    pub n_classes: usize,
    /// Centreness branch and loss (NeRF-Det: true; GO-N3RDet: false).
    pub centerness: bool,
    /// Level-selection threshold (27).
    pub pts_assign_threshold: usize,
    /// Top-k by centreness (18).
    pub pts_center_threshold: usize,
    /// Candidates per level before NMS (1000).
    pub nms_pre: usize,
    /// Score threshold (0.01).
    pub score_thr: f64,
    /// NMS IoU threshold (0.25).
    pub iou_thr: f64,
}

/// Ray samplers (docs/decisions.md, "DIS").
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Sampler {
    /// Render the stratified uniform samples (NeRF-Det).
    Uniform,
    /// Double Importance Sampling (paper Eqs. 10-18).
    Dis,
}

/// Which samples DIS renders from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RenderFrom {
    /// The importance samples only ("DIS 128").
    Importance,
    /// Importance and uniform samples merged ("Us 64 + DIS 64").
    Union,
}

/// The NeRF branch (docs/decisions.md, "NeRF branch", "DIS", "OOM"): shared MLP, voxel opacity, rendering, DIS, OOM.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NerfConfig {
    /// Channels of the shared `mapping` Linear (32); the NeRF feature is 2·(3 + this).
    pub mapping_channels: usize,
    /// Hidden width of the base MLP (256).
    pub net_width: usize,
    /// Base layers (4); the input is concatenated after the last.
    pub net_depth: usize,
    /// Width of the colour head's hidden layer (128).
    pub net_width_condition: usize,
    /// Position-encoding frequencies (10).
    pub pos_freqs: usize,
    /// View-direction encoding frequencies (4).
    pub dir_freqs: usize,
    /// Rays per step, drawn from the target views' pixels with depth (2048).
    pub n_rays: usize,
    /// Near and far ray bounds in metres (0.2, 8.0).
    pub near: f64,
    /// Far bound.
    pub far: f64,
    /// Stratified uniform samples per ray (128 paper, 64 NeRF-Det).
    pub n_uniform: usize,
    /// `uniform` or `dis`.
    pub sampler: Sampler,
    /// DIS samples per ray (128).
    pub n_importance: usize,
    /// `importance` or `union`.
    pub render_from: RenderFrom,
    /// DIS voxel-proximity neighbours k (8).
    pub dis_knn: usize,
    /// DIS weight of the ray density α (0.5).
    pub dis_alpha: f64,
    /// DIS weight of the voxel-proximity density β (0.5).
    pub dis_beta: f64,
    /// Depth loss on rendered depth (L_d).
    pub depth_loss: bool,
    /// Scale the voxel features by the opacity (Eq. 22; off is the "without opacity" ablation).
    pub opacity_scaling: bool,
    /// OOM: per-view opacities, the consistency loss and the distance-weighted opacity (Eqs. 19-21).
    pub oom: bool,
    /// OOM views per voxel K (8): the nearest valid views.
    pub oom_views: usize,
    /// Weight of L_opacity (1).
    pub oom_loss_weight: f64,
    /// Stop the NeRF branch's gradient into the backbone and FPN (an ablation: the branch then shapes the
    /// volume only through the opacity and its own parameters).
    #[serde(default)]
    pub detach_features: bool,
    /// Let the NeRF losses reach PEOM's offsets through the sample positions p_s, the adjusted pixels and OOM's
    /// distances d_ij (`true`, our reading of the paper). `false` is the released code's coupling: the branch
    /// sees the positions and pixels as constants (docs/decisions.md, "NeRF couplings").
    #[serde(default = "default_true")]
    pub offset_gradient: bool,
    /// Steps over which the opacity gate is blended from fully open (1) to α: the volume is scaled by
    /// (1 − t) + t·α with t = min(step / K, 1); 0 = no warm-up. Evaluation always uses α.
    #[serde(default)]
    pub gate_warmup_steps: u64,
    /// Initial bias of the density output layer (0 = the reference's zero bias); a positive value starts the
    /// gate open (α ≈ 1 − exp(−bias)).
    #[serde(default)]
    pub density_bias_init: f64,
    /// The activation that turns the density layer's output into σ for the voxel opacity (the gate and OOM's
    /// per-view opacities): `relu` (the reference; a voxel with σ ≤ 0 gets no gradient, an absorbing state) or
    /// `softplus` (never flat). Rendering keeps ReLU.
    #[serde(default)]
    pub opacity_activation: DensityActivation,
    /// A floor under Σ w in the rendered depth Σ w·z / (max(Σ w, floor) + 1e-8). 0 is the reference, whose
    /// depth loss has a gradient that grows as 1/Σ w on nearly empty rays; a floor bounds it by 1/floor and
    /// leaves rays with Σ w ≥ floor as they are.
    #[serde(default)]
    pub depth_weight_floor: f64,
}

/// How the density layer's output becomes σ ≥ 0 (docs/decisions.md, "NeRF couplings").
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DensityActivation {
    /// max(0, x): the reference.
    #[default]
    Relu,
    /// ln(1 + eˣ): positive gradient everywhere.
    Softplus,
}

/// The training-time data pipeline (docs/reference.md, "Multi-view pipeline"): frames drawn per scene, NeRF
/// targets, image size, padding, ray margin, the grid origin and its training shift.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineConfig {
    /// Frames drawn per scene (sources + targets): 101 train / 201 test in the paper.
    pub n_images: usize,
    /// Of those, NeRF target views (30 train / 1 test); they never appear among the sources.
    pub nerf_target_views: usize,
    /// Resize target (W, H) = (480, 360): s = min(W/max(h,w), H/min(h,w)).
    pub image_size: [usize; 2],
    /// Pad height and width to a multiple of this (10).
    pub pad_divisor: usize,
    /// Pixels skipped at each border of a target view's ray grid (10).
    pub margin: usize,
    /// Grid origin in the aligned frame ([0, 0, 0.5]).
    pub origin: [f64; 3],
    /// Std of the training-time Gaussian shift of the origin in x and y (0.7 m).
    pub origin_shift_std: f64,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self {
            n_images: 101,
            nerf_target_views: 30,
            image_size: [480, 360],
            pad_divisor: 10,
            margin: 10,
            origin: [0.0, 0.0, 0.5],
            origin_shift_std: 0.7,
        }
    }
}

/// Optimiser and schedule (docs/reference.md, "Optimiser", "Schedule").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// AdamW base learning rate (2e-4).
    pub lr: f64,
    /// Decoupled weight decay (0.01).
    pub weight_decay: f64,
    /// Learning-rate multiplier of parameters whose name contains "backbone" (0.1).
    pub backbone_lr_mult: f64,
    /// Global L2 gradient-norm clip (35; 0 disables).
    pub grad_clip: f64,
    /// Epochs (15).
    pub epochs: usize,
    /// MultiStepLR milestones in epochs ([8, 11, 13]).
    pub milestones: Vec<usize>,
    /// MultiStepLR factor (0.1).
    pub gamma: f64,
    /// RepeatDataset factor: passes over the train split per epoch (8).
    pub repeat: usize,
    /// Checkpoints kept in a run directory (the newest N).
    pub keep_checkpoints: usize,
    /// Scenes per optimiser step (docs/decisions.md, "Batches"): their gradients are averaged in scene order,
    /// BN statistics stay per scene. An epoch is ⌊scenes · repeat / batch_size⌋ steps.
    #[serde(default = "one")]
    pub batch_size: usize,
}

fn one() -> usize {
    1
}

impl TrainConfig {
    /// Stretches the epochs and milestones over `steps` steps on `n_train` scenes: `repeat` = steps / (epochs ·
    /// scenes), rounded, at least one pass (the demo and the ablation rows train a fixed number of steps).
    pub fn fit_repeat(&mut self, steps: u64, n_train: usize) {
        let per_epoch = (steps as f64 / self.epochs as f64).max(1.0);
        self.repeat = ((per_epoch / n_train as f64).round() as usize).max(1);
    }
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            lr: 2e-4,
            weight_decay: 0.01,
            backbone_lr_mult: 0.1,
            grad_clip: 35.0,
            epochs: 15,
            milestones: vec![8, 11, 13],
            gamma: 0.1,
            repeat: 8,
            keep_checkpoints: 2,
            batch_size: 1,
        }
    }
}

/// A whole model + data configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Preset name or a label.
    pub name: String,
    /// Backbone.
    pub backbone: BackboneConfig,
    /// FPN.
    pub fpn: FpnConfig,
    /// Volume.
    pub volume: VolumeConfig,
    /// 3D neck.
    pub neck: NeckConfig,
    /// Head.
    pub head: HeadConfig,
    /// NeRF branch (absent: the detection path only, as ImVoxelNet).
    #[serde(default)]
    pub nerf: Option<NerfConfig>,
    /// Training-time data pipeline.
    pub data: PipelineConfig,
    /// Optimiser and schedule (the paper's values when the section is absent).
    #[serde(default)]
    pub train: TrainConfig,
    /// Frames drawn per scene at test time (201 in the paper: 200 sources + 1 target).
    pub test_n_images: usize,
    /// Config format. 1 (absent): `backbone.frozen_stages = 0` meant "nothing frozen"; it is read as -1 with
    /// a warning. 2: mmdet's meaning, 0 = the stem. Written configs (checkpoints, run folders) carry 2.
    #[serde(default = "format_v1")]
    pub format: u32,
}

/// The config format this version writes.
pub const CONFIG_FORMAT: u32 = 2;

fn format_v1() -> u32 {
    1
}

impl Config {
    /// Switches to the reference's fine-tuning protocol (docs/decisions.md, "Protocols"), the one the paper
    /// presets use over ImageNet weights: AdamW at lr 2e-4 with weight decay 0.01, the backbone at 0.1× the
    /// rate, clipping at 35, the stem and `layer1` frozen (`frozen_stages = 1`) and every BN in eval mode.
    pub fn use_finetune_protocol(&mut self) {
        let t = &mut self.train;
        t.lr = 2e-4;
        t.weight_decay = 0.01;
        t.backbone_lr_mult = 0.1;
        t.grad_clip = 35.0;
        self.backbone.frozen_stages = 1;
        self.backbone.norm_eval = true;
    }

    /// Parses TOML text (unknown keys are errors) and validates it; `origin` names the source in messages.
    pub fn from_toml(text: &str, origin: &str) -> Result<Config> {
        let mut c: Config =
            toml::from_str(text).map_err(|e| Error::msg(format!("{origin}: {e}")))?;
        if c.format > CONFIG_FORMAT {
            return Err(Error::msg(format!(
                "{origin}: format = {} is newer than this version understands ({CONFIG_FORMAT})",
                c.format
            )));
        }
        if c.format < 2 && c.backbone.frozen_stages == 0 {
            // format 1's 0 froze nothing; mmdet's 0 freezes the stem. Keep the old behaviour, say so once.
            c.backbone.frozen_stages = -1;
            static ONCE: std::sync::Once = std::sync::Once::new();
            ONCE.call_once(|| {
                eprintln!(
                    "warning: {origin}: backbone.frozen_stages = 0 is read as -1 (nothing frozen), its meaning \
                     before config format 2; add `format = 2` for mmdet's meaning (0 = the stem) or write -1"
                )
            });
        }
        c.format = CONFIG_FORMAT;
        c.validate()
            .map_err(|e| Error::msg(format!("{origin}: {e}")))?;
        Ok(c)
    }

    /// A preset by name, or a TOML file by path.
    pub fn load(name_or_path: &str) -> Result<Config> {
        if let Some((_, t)) = PRESETS.iter().find(|(n, _)| *n == name_or_path) {
            return Config::from_toml(t, &format!("preset {name_or_path}"));
        }
        let p = std::path::Path::new(name_or_path);
        if !p.exists() {
            let names: Vec<&str> = PRESETS.iter().map(|p| p.0).collect();
            return Err(Error::msg(format!(
                "'{name_or_path}' is neither a preset ({}) nor a file",
                names.join(", ")
            )));
        }
        let t =
            std::fs::read_to_string(p).map_err(|e| Error::at(p, format!("cannot read: {e}")))?;
        Config::from_toml(&t, &p.display().to_string())
    }

    /// The TOML text of a preset.
    pub fn preset_text(name: &str) -> Option<&'static str> {
        PRESETS.iter().find(|(n, _)| *n == name).map(|p| p.1)
    }

    /// Checks that values are possible, naming the key when not.
    pub fn validate(&self) -> Result<()> {
        self.backbone.validate()?;
        self.fpn.validate()?;
        self.volume.validate()?;
        self.neck.validate()?;
        self.head.validate()?;
        let d = &self.data;
        if d.n_images == 0 || self.test_n_images == 0 {
            return bad("data.n_images and test_n_images must be positive");
        }
        if d.nerf_target_views >= d.n_images {
            return bad(format!(
                "data.nerf_target_views = {} must be smaller than data.n_images = {}",
                d.nerf_target_views, d.n_images
            ));
        }
        if d.image_size.iter().any(|&s| s < 32) {
            return bad(format!(
                "data.image_size = {:?}: each side must be at least 32 pixels",
                d.image_size
            ));
        }
        if d.pad_divisor == 0 {
            return bad("data.pad_divisor must be positive");
        }
        if let Some(nf) = &self.nerf {
            nf.validate()?;
            if d.nerf_target_views == 0 {
                return bad("a config with [nerf] needs data.nerf_target_views > 0");
            }
        }
        self.train.validate()
    }

    /// The config as TOML.
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("config serialises")
    }
}

/// An invalid config value: the message names the key.
fn bad<T>(message: impl Into<String>) -> Result<T> {
    Err(Error::msg(message))
}

impl BackboneConfig {
    /// Checks the `[backbone]` section; the error names the key.
    pub fn validate(&self) -> Result<()> {
        if ![18, 34, 50, 101].contains(&self.depth) {
            return bad(format!(
                "backbone.depth = {} must be 18, 34, 50 or 101",
                self.depth
            ));
        }
        if !(self.width > 0.0 && self.width <= 4.0) {
            return bad(format!("backbone.width = {} must be in (0, 4]", self.width));
        }
        if !(-1..=4).contains(&self.frozen_stages) {
            return bad(format!(
                "backbone.frozen_stages = {} must be -1 (nothing frozen), 0 (the stem) or 1..4 (the stem and layers 1..N)",
                self.frozen_stages
            ));
        }
        if self.recompute && !self.norm_eval {
            return bad(
                "backbone.recompute = true needs backbone.norm_eval = true (batch statistics over all \
                    views cannot be recomputed one view at a time)",
            );
        }
        Ok(())
    }
}

impl FpnConfig {
    /// Checks the `[fpn]` section; the error names the key.
    pub fn validate(&self) -> Result<()> {
        if self.out_channels == 0 {
            return bad("fpn.out_channels must be positive");
        }
        Ok(())
    }
}

impl VolumeConfig {
    /// Checks the `[volume]` section; the error names the key.
    pub fn validate(&self) -> Result<()> {
        if self.n_voxels.iter().any(|&n| n < 4 || n % 4 != 0) {
            return bad(format!(
                "volume.n_voxels = {:?}: every size must be a positive multiple of 4 (three neck levels)",
                self.n_voxels
            ));
        }
        if self.voxel_size.iter().any(|&s| !(s > 0.0 && s.is_finite())) {
            return bad(format!(
                "volume.voxel_size = {:?} must be positive",
                self.voxel_size
            ));
        }
        if !(self.max_offset >= 0.0 && self.max_offset.is_finite()) {
            return bad(format!(
                "volume.max_offset = {} must be non-negative",
                self.max_offset
            ));
        }
        if self.offset_hidden == 0 {
            return bad("volume.offset_hidden must be positive");
        }
        Ok(())
    }
}

impl NeckConfig {
    /// Checks the `[neck]` section; the error names the key.
    pub fn validate(&self) -> Result<()> {
        if self.out_channels == 0 {
            return bad("neck.out_channels must be positive");
        }
        Ok(())
    }
}

impl HeadConfig {
    /// Checks the `[head]` section; the error names the key.
    pub fn validate(&self) -> Result<()> {
        if self.n_classes == 0 {
            return bad("head.n_classes must be positive");
        }
        if self.pts_center_threshold == 0 || self.pts_assign_threshold == 0 {
            return bad("head.pts_assign_threshold and head.pts_center_threshold must be positive");
        }
        if !(0.0..1.0).contains(&self.score_thr) {
            return bad(format!(
                "head.score_thr = {} must be in [0, 1)",
                self.score_thr
            ));
        }
        if !(self.iou_thr > 0.0 && self.iou_thr <= 1.0) {
            return bad(format!("head.iou_thr = {} must be in (0, 1]", self.iou_thr));
        }
        Ok(())
    }
}

impl TrainConfig {
    /// Checks the `[train]` section; the error names the key.
    pub fn validate(&self) -> Result<()> {
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return bad(format!("train.lr = {} must be positive", self.lr));
        }
        if !(self.weight_decay >= 0.0 && self.backbone_lr_mult >= 0.0 && self.grad_clip >= 0.0) {
            return bad(
                "train.weight_decay, train.backbone_lr_mult and train.grad_clip must be non-negative",
            );
        }
        if self.epochs == 0
            || self.repeat == 0
            || self.keep_checkpoints == 0
            || self.batch_size == 0
        {
            return bad(
                "train.epochs, train.repeat, train.keep_checkpoints and train.batch_size must be positive",
            );
        }
        if self.milestones.windows(2).any(|w| w[0] >= w[1]) {
            return bad(format!(
                "train.milestones = {:?} must be strictly increasing",
                self.milestones
            ));
        }
        if !(self.gamma > 0.0 && self.gamma <= 1.0) {
            return bad(format!("train.gamma = {} must be in (0, 1]", self.gamma));
        }
        Ok(())
    }
}

impl NerfConfig {
    /// Checks the `[nerf]` section; the error names the key.
    pub fn validate(&self) -> Result<()> {
        if self.mapping_channels == 0
            || self.net_width == 0
            || self.net_depth == 0
            || self.net_width_condition == 0
        {
            return bad(
                "nerf: mapping_channels, net_width, net_depth and net_width_condition must be positive",
            );
        }
        if self.n_rays == 0 || self.n_uniform < 2 {
            return bad("nerf.n_rays must be positive and nerf.n_uniform at least 2");
        }
        if !(self.near > 0.0 && self.far > self.near) {
            return bad(format!(
                "nerf.near = {} and nerf.far = {} need 0 < near < far",
                self.near, self.far
            ));
        }
        if self.sampler == Sampler::Dis && (self.n_importance == 0 || self.dis_knn == 0) {
            return bad("nerf.sampler = \"dis\" needs nerf.n_importance and nerf.dis_knn > 0");
        }
        if !(self.dis_alpha >= 0.0 && self.dis_beta >= 0.0 && self.dis_alpha + self.dis_beta > 0.0)
        {
            return bad("nerf.dis_alpha and nerf.dis_beta must be non-negative, not both 0");
        }
        if self.oom && self.oom_views == 0 {
            return bad("nerf.oom needs nerf.oom_views > 0");
        }
        if !(0.0..1.0).contains(&self.depth_weight_floor) {
            return bad(format!(
                "nerf.depth_weight_floor = {} must be in [0, 1)",
                self.depth_weight_floor
            ));
        }
        if !self.density_bias_init.is_finite() {
            return bad("nerf.density_bias_init must be finite");
        }
        Ok(())
    }
}
