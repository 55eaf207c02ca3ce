//! The multi-view pipeline: view choice, resize rule, normalisation and padding, rescaled intrinsics, target
//! rays that hit the surfaces at their target depth, origin shift, and the background prefetcher.

use std::sync::Arc;

use go_n3rdet::SeededRng;
use go_n3rdet::data::pipeline::{
    IMAGENET_MEAN, IMAGENET_STD, PipelineConfig, Prefetcher, prepare, rescaled_size,
    resize_bilinear, select_views,
};
use go_n3rdet::data::synth::{SynthOptions, generate};
use go_n3rdet::data::{Layout, scannet};
use nalgebra::Vector3;

#[test]
fn view_selection_follows_the_reference() {
    let mut rng = SeededRng::new(1);
    let (src, tgt) = select_views(300, 101, 30, &mut rng);
    assert_eq!(tgt.len(), 30);
    assert_eq!(src.len(), 71);
    assert!(
        src.windows(2).all(|w| w[0] < w[1]),
        "sources sorted and unique"
    );
    assert!(
        tgt.iter().all(|t| !src.contains(t)),
        "targets never among sources"
    );
    // same seed, same choice; another seed, another
    assert_eq!(
        select_views(300, 101, 30, &mut SeededRng::new(1)),
        (src.clone(), tgt.clone())
    );
    assert_ne!(select_views(300, 101, 30, &mut SeededRng::new(2)).0, src);
    // fewer frames than draws: with replacement, duplicates removed
    let (s2, t2) = select_views(20, 101, 30, &mut SeededRng::new(3));
    assert!(s2.len() <= 20 && t2.len() == 30);
    assert!(s2.iter().all(|f| !t2.contains(f)));
}

#[test]
fn resize_rule_and_bilinear_values() {
    assert_eq!(rescaled_size(1296, 968, [480, 360]), (480, 359));
    assert_eq!(rescaled_size(640, 480, [480, 360]), (480, 360));
    assert_eq!(rescaled_size(256, 192, [480, 360]), (480, 360));
    // a horizontal ramp v = x stays a ramp: dst x maps to src (x + 0.5)·s - 0.5
    let (w, h) = (8, 2);
    let src: Vec<f32> = (0..h).flat_map(|_| (0..w).map(|x| x as f32)).collect();
    let out = resize_bilinear(&src, w, h, 1, 4, 1);
    assert_eq!(out, vec![0.5, 2.5, 4.5, 6.5]);
    let up = resize_bilinear(&src, w, h, 1, 16, 2);
    assert_eq!(up[0], 0.0); // clamped at the border
    assert_eq!(up[3], 1.25); // (3 + 0.5)/2 - 0.5
}

fn scene(
    views: usize,
    w: usize,
    h: usize,
) -> (
    tempfile::TempDir,
    go_n3rdet::data::Scene,
    go_n3rdet::data::synth::SynthScene,
) {
    let dir = tempfile::tempdir().unwrap();
    let o = SynthOptions {
        scenes: 1,
        views,
        seed: 8,
        width: w,
        height: h,
        layout: Layout::Scannet,
        splits: vec!["train".into()],
    };
    let s = generate(dir.path(), &o, &|_, _| {}).unwrap().remove(0);
    let r = scannet::read_scene(dir.path(), &s.name).unwrap();
    (dir, r, s)
}

#[test]
fn batch_is_normalised_padded_and_rescaled() {
    let (_d, r, _) = scene(8, 64, 47);
    let cfg = PipelineConfig {
        n_images: 6,
        nerf_target_views: 2,
        image_size: [96, 72],
        ..PipelineConfig::default()
    };
    let b = prepare(&r, &cfg, 5, false).unwrap();
    let (h, w) = b.image_hw;
    assert_eq!((w, h), rescaled_size(64, 47, [96, 72]));
    assert_eq!(b.images.shape(), [4, 3, 80, 100]); // padded to /10
    assert_eq!(b.colors.shape(), b.images.shape());
    assert_eq!(b.origin, [0.0, 0.0, 0.5], "no shift at test time");
    // normalisation of one pixel against the colour in [0, 1]
    for c in 0..3 {
        let v = b.colors.at(&[1, c, 10, 20]) as f64 * 255.0;
        let n = b.images.at(&[1, c, 10, 20]) as f64;
        assert!((n - (v - IMAGENET_MEAN[c]) / IMAGENET_STD[c]).abs() < 1e-4);
        assert_eq!(b.images.at(&[1, c, 79, 99]), 0.0, "padding is zero");
    }
    // intrinsics: a world point projects to the original pixel times the resize factors
    let p = Vector3::new(0.3, -0.2, 1.0);
    let orig = &r.frames[b.source_frames[0]].camera;
    let (u0, v0, _) = orig.project(&p);
    let (u1, v1, _) = b.cameras[0].project(&p);
    assert!((u1 - u0 * w as f64 / 64.0).abs() < 1e-9 && (v1 - v0 * h as f64 / 47.0).abs() < 1e-9);
    // training shifts the origin in x and y only
    let t = prepare(&r, &cfg, 5, true).unwrap();
    assert!(t.origin[0] != 0.0 && t.origin[1] != 0.0 && t.origin[2] == 0.5);
    assert_eq!(
        t.source_frames, b.source_frames,
        "view choice depends on the seed only"
    );
}

#[test]
fn target_rays_hit_the_surface_at_their_depth() {
    let (_d, r, s) = scene(6, 64, 48);
    // no resize (the target size equals the source size), so depths are exact samples
    let cfg = PipelineConfig {
        n_images: 6,
        nerf_target_views: 2,
        image_size: [64, 64],
        margin: 4,
        ..PipelineConfig::default()
    };
    let b = prepare(&r, &cfg, 2, false).unwrap();
    assert_eq!(b.targets.len(), 2);
    for t in &b.targets {
        assert_eq!(t.grid, (40, 56));
        assert_eq!(t.dirs.len(), 40 * 56);
        let o = Vector3::new(t.origin[0] as f64, t.origin[1] as f64, t.origin[2] as f64);
        for (d, &z) in t.dirs.iter().zip(&t.depth) {
            let p = o + Vector3::new(d[0] as f64, d[1] as f64, d[2] as f64) * z as f64;
            let mut dist = s.room.interior().surface_distance(&p);
            for ob in &s.room.objects {
                for part in &ob.parts {
                    dist = dist.min(part.aabb.surface_distance(&p));
                }
            }
            assert!(dist < 0.003, "ray point {p:?} is {dist} m off the surfaces");
        }
        assert!(
            t.rgb
                .iter()
                .all(|c| c.iter().all(|v| (0.0..=1.0).contains(v)))
        );
    }
}

#[test]
fn prefetcher_yields_the_same_batches_in_order() {
    let (_d, r, _) = scene(6, 32, 24);
    let cfg = PipelineConfig {
        n_images: 4,
        nerf_target_views: 1,
        image_size: [32, 24],
        ..PipelineConfig::default()
    };
    let sc = Arc::new(r);
    let jobs: Vec<_> = (0..3).map(|i| (sc.clone(), 10 + i)).collect();
    let got: Vec<_> = Prefetcher::new(jobs, cfg.clone(), true)
        .map(|b| b.unwrap())
        .collect();
    assert_eq!(got.len(), 3);
    for (i, g) in got.iter().enumerate() {
        let want = prepare(&sc, &cfg, 10 + i as u64, true).unwrap();
        assert!(g.images.bit_eq(&want.images));
        assert_eq!(g.source_frames, want.source_frames);
        assert_eq!(g.origin, want.origin);
    }
}
