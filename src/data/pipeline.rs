//! The multi-view pipeline (docs/reference.md, "Multi-view pipeline"): seeded selection of source and NeRF target
//! views, resize
//! keeping the aspect ratio, ImageNet normalisation, padding to a divisor, intrinsics rescaled to match, NeRF
//! target rays, and the training-time random shift of the grid origin. [`Prefetcher`] prepares scenes on a
//! background thread so loading and decoding overlap with compute.
//!
//! Deviations from the reference, on purpose: colours are RGB on both sides of the photometric loss (the
//! reference uses BGR on both sides); intrinsics are rescaled by the exact per-axis factors new_w/ori_w and
//! new_h/ori_h (the reference uses ori_h/img_h for both axes, 0.1% off for 1296x968 sources).

use std::sync::mpsc::{Receiver, sync_channel};

use nalgebra::Matrix4;

pub use crate::config::PipelineConfig;
use crate::data::io::DepthMap;
use crate::data::scene::{GtBox, Scene};
use crate::error::Result;
use crate::geometry::Camera;
use crate::tensor::{SeededRng, Tensor};

/// ImageNet mean (RGB, 0..255).
pub const IMAGENET_MEAN: [f64; 3] = [123.675, 116.28, 103.53];
/// ImageNet std (RGB, 0..255).
pub const IMAGENET_STD: [f64; 3] = [58.395, 57.12, 57.375];

/// The rays of one NeRF target view: one per pixel of the grid inside the margin, row-major.
#[derive(Clone, Debug)]
pub struct TargetRays {
    /// Camera centre (shared by all rays).
    pub origin: [f32; 3],
    /// Ray directions with camera-frame z = 1 (the ray parameter is camera depth), (R, 3).
    pub dirs: Vec<[f32; 3]>,
    /// Target colours in [0, 1], RGB, (R, 3).
    pub rgb: Vec<[f32; 3]>,
    /// Target depths in metres (0 = unknown), (R).
    pub depth: Vec<f32>,
    /// Whether the view has a depth map (without one, every pixel is a ray and only L_c trains on it).
    pub has_depth: bool,
    /// Grid size (rows, cols).
    pub grid: (usize, usize),
    /// Frame index in the scene.
    pub frame: usize,
}

/// The model's input for one scene.
#[derive(Clone, Debug)]
pub struct ViewBatch {
    /// Scene id.
    pub scene: String,
    /// Normalised source images, padded: (V, 3, Hp, Wp).
    pub images: Tensor<f32>,
    /// Source colours in [0, 1] (RGB), padded with 0: (V, 3, Hp, Wp); what the NeRF projector samples.
    pub colors: Tensor<f32>,
    /// Resized image size (h, w) before padding.
    pub image_hw: (usize, usize),
    /// Source cameras with intrinsics rescaled to the resized images.
    pub cameras: Vec<Camera>,
    /// Source depth maps resized to the images (if the scene has depth).
    pub depths: Option<Vec<DepthMap>>,
    /// Frame indices of the sources (sorted).
    pub source_frames: Vec<usize>,
    /// NeRF target rays (empty when `nerf_target_views` is 0).
    pub targets: Vec<TargetRays>,
    /// Grid origin for this sample (shifted in training).
    pub origin: [f64; 3],
    /// Ground-truth boxes.
    pub boxes: Vec<GtBox>,
    /// The seed the sample was prepared with (the NeRF branch draws its rays and jitter from it).
    pub seed: u64,
}

/// Reference §4.4 view choice: `n_images` draws (without replacement unless the scene has fewer frames), of
/// which `n_targets` positions (without replacement) are NeRF targets; the sources are the other drawn frames,
/// deduplicated and sorted. Returns (sources, targets).
pub fn select_views(
    n_frames: usize,
    n_images: usize,
    n_targets: usize,
    rng: &mut SeededRng,
) -> (Vec<usize>, Vec<usize>) {
    assert!(n_frames > 0, "select_views: scene without frames");
    let drawn: Vec<usize> = if n_frames >= n_images {
        rng.choose_distinct(n_frames, n_images)
    } else {
        (0..n_images).map(|_| rng.below(n_frames)).collect()
    };
    let nt = n_targets.min(drawn.len().saturating_sub(1));
    let pos = rng.choose_distinct(drawn.len(), nt);
    let targets: Vec<usize> = pos.iter().map(|&p| drawn[p]).collect();
    let mut sources: Vec<usize> = drawn
        .iter()
        .copied()
        .filter(|f| !targets.contains(f))
        .collect();
    sources.sort_unstable();
    sources.dedup();
    (sources, targets)
}

/// mmcv keep-ratio rescale: s = min(W/max(h,w), H/min(h,w)); new size (int(w s + 0.5), int(h s + 0.5)).
pub fn rescaled_size(w: usize, h: usize, target: [usize; 2]) -> (usize, usize) {
    let s = (target[0] as f64 / w.max(h) as f64).min(target[1] as f64 / w.min(h) as f64);
    (
        ((w as f64 * s) + 0.5) as usize,
        ((h as f64 * s) + 0.5) as usize,
    )
}

/// Bilinear resize with half-pixel centres (OpenCV `INTER_LINEAR`), channels last: `src` (h, w, c) -> (nh, nw, c).
pub fn resize_bilinear(
    src: &[f32],
    w: usize,
    h: usize,
    c: usize,
    nw: usize,
    nh: usize,
) -> Vec<f32> {
    let taps = |n_in: usize, n_out: usize| -> Vec<(usize, usize, f32)> {
        let scale = n_in as f64 / n_out as f64;
        (0..n_out)
            .map(|o| {
                let s = ((o as f64 + 0.5) * scale - 0.5).max(0.0);
                let i0 = (s.floor() as usize).min(n_in - 1);
                let i1 = (i0 + 1).min(n_in - 1);
                (i0, i1, (s - i0 as f64) as f32)
            })
            .collect()
    };
    let (tx, ty) = (taps(w, nw), taps(h, nh));
    let mut out = vec![0.0f32; nw * nh * c];
    for (y, &(y0, y1, fy)) in ty.iter().enumerate() {
        for (x, &(x0, x1, fx)) in tx.iter().enumerate() {
            for k in 0..c {
                let p = |yy: usize, xx: usize| src[(yy * w + xx) * c + k];
                let top = p(y0, x0) * (1.0 - fx) + p(y0, x1) * fx;
                let bot = p(y1, x0) * (1.0 - fx) + p(y1, x1) * fx;
                out[(y * nw + x) * c + k] = top * (1.0 - fy) + bot * fy;
            }
        }
    }
    out
}

fn rescale_intrinsic(k: &Matrix4<f64>, sx: f64, sy: f64) -> Matrix4<f64> {
    let mut k2 = *k;
    for c in 0..4 {
        k2[(0, c)] *= sx;
        k2[(1, c)] *= sy;
    }
    k2
}

struct Loaded {
    rgb: Vec<f32>, // resized (h, w, 3), 0..255
    depth: Option<DepthMap>,
    camera: Camera,
    w: usize,
    h: usize,
}

fn load_view(scene: &Scene, i: usize, target: [usize; 2]) -> Result<Loaded> {
    let img = scene.load_rgb(i)?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    let (nw, nh) = rescaled_size(w, h, target);
    let src: Vec<f32> = img.as_raw().iter().map(|&v| v as f32).collect();
    let rgb = if (nw, nh) == (w, h) {
        src
    } else {
        resize_bilinear(&src, w, h, 3, nw, nh)
    };
    let depth = scene.load_depth(i)?.map(|d| {
        let data = if (d.width, d.height) == (nw, nh) {
            d.data.clone()
        } else {
            resize_bilinear(&d.data, d.width, d.height, 1, nw, nh)
        };
        DepthMap {
            width: nw,
            height: nh,
            data,
        }
    });
    let cam = &scene.frames[i].camera;
    let camera = Camera {
        intrinsic: rescale_intrinsic(&cam.intrinsic, nw as f64 / w as f64, nh as f64 / h as f64),
        cam_to_world: cam.cam_to_world,
    };
    Ok(Loaded {
        rgb,
        depth,
        camera,
        w: nw,
        h: nh,
    })
}

fn target_rays(v: &Loaded, frame: usize, margin: usize) -> TargetRays {
    let (u0, u1) = (margin.min(v.w), v.w.saturating_sub(margin));
    let (v0, v1) = (margin.min(v.h), v.h.saturating_sub(margin));
    let c = v.camera.center();
    let mut dirs = Vec::new();
    let mut rgb = Vec::new();
    let mut depth = Vec::new();
    for y in v0..v1 {
        for x in u0..u1 {
            let d = v.camera.ray_dir(x as f64 + 0.5, y as f64 + 0.5);
            dirs.push([d.x as f32, d.y as f32, d.z as f32]);
            let p = (y * v.w + x) * 3;
            rgb.push([v.rgb[p] / 255.0, v.rgb[p + 1] / 255.0, v.rgb[p + 2] / 255.0]);
            depth.push(v.depth.as_ref().map_or(0.0, |d| d.data[y * v.w + x]));
        }
    }
    TargetRays {
        origin: [c.x as f32, c.y as f32, c.z as f32],
        dirs,
        rgb,
        depth,
        has_depth: v.depth.is_some(),
        grid: (v1 - v0, u1 - u0),
        frame,
    }
}

/// Prepares one scene: view choice from `seed`, loading, resizing, normalisation, padding, rays, origin shift
/// (when `training`).
pub fn prepare(
    scene: &Scene,
    cfg: &PipelineConfig,
    seed: u64,
    training: bool,
) -> Result<ViewBatch> {
    let mut rng = SeededRng::new(seed);
    let (sources, targets) = select_views(
        scene.frames.len(),
        cfg.n_images,
        cfg.nerf_target_views,
        &mut rng,
    );
    let views: Vec<Loaded> = sources
        .iter()
        .map(|&i| load_view(scene, i, cfg.image_size))
        .collect::<Result<_>>()?;
    let (h, w) = (views[0].h, views[0].w);
    if let Some(v) = views.iter().find(|v| (v.h, v.w) != (h, w)) {
        return Err(crate::error::Error::msg(format!(
            "scene {}: frames have different sizes ({}x{} and {}x{})",
            scene.name, w, h, v.w, v.h
        )));
    }
    let div = cfg.pad_divisor.max(1);
    let (hp, wp) = (h.div_ceil(div) * div, w.div_ceil(div) * div);
    let nv = views.len();
    let mut images = vec![0.0f32; nv * 3 * hp * wp];
    let mut colors = vec![0.0f32; nv * 3 * hp * wp];
    for (vi, v) in views.iter().enumerate() {
        for c in 0..3 {
            let plane = (vi * 3 + c) * hp * wp;
            for y in 0..h {
                for x in 0..w {
                    let val = v.rgb[(y * w + x) * 3 + c];
                    images[plane + y * wp + x] =
                        ((val as f64 - IMAGENET_MEAN[c]) / IMAGENET_STD[c]) as f32;
                    colors[plane + y * wp + x] = val / 255.0;
                }
            }
        }
    }
    let target_rays: Vec<TargetRays> = targets
        .iter()
        .map(|&t| load_view(scene, t, cfg.image_size).map(|v| target_rays(&v, t, cfg.margin)))
        .collect::<Result<_>>()?;
    let mut origin = cfg.origin;
    if training && cfg.origin_shift_std > 0.0 {
        origin[0] += cfg.origin_shift_std * rng.normal();
        origin[1] += cfg.origin_shift_std * rng.normal();
    }
    let has_depth = views.iter().all(|v| v.depth.is_some());
    let cameras = views.iter().map(|v| v.camera.clone()).collect();
    let depths = has_depth.then(|| views.into_iter().map(|v| v.depth.unwrap()).collect());
    Ok(ViewBatch {
        scene: scene.name.clone(),
        images: Tensor::from_vec(images, &[nv, 3, hp, wp]),
        colors: Tensor::from_vec(colors, &[nv, 3, hp, wp]),
        image_hw: (h, w),
        cameras,
        depths,
        source_frames: sources,
        targets: target_rays,
        origin,
        boxes: scene.boxes.clone(),
        seed,
    })
}

/// Prepares scenes on a background thread, one ahead of the consumer, in job order.
pub struct Prefetcher {
    rx: Receiver<Result<ViewBatch>>,
    handle: Option<std::thread::JoinHandle<()>>,
}

impl Prefetcher {
    /// Starts preparing `jobs` (scene, seed) in order.
    pub fn new(
        jobs: Vec<(std::sync::Arc<Scene>, u64)>,
        cfg: PipelineConfig,
        training: bool,
    ) -> Self {
        let (tx, rx) = sync_channel(1);
        let handle = std::thread::spawn(move || {
            for (scene, seed) in jobs {
                if tx.send(prepare(&scene, &cfg, seed, training)).is_err() {
                    break;
                }
            }
        });
        Self {
            rx,
            handle: Some(handle),
        }
    }
}

impl Iterator for Prefetcher {
    type Item = Result<ViewBatch>;
    fn next(&mut self) -> Option<Self::Item> {
        match self.rx.recv() {
            Ok(v) => Some(v),
            Err(_) => {
                if let Some(h) = self.handle.take() {
                    let _ = h.join();
                }
                None
            }
        }
    }
}
