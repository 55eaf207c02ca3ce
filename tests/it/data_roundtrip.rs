//! What `synth` writes, both readers read back exactly; the same seed gives byte-identical files.

use std::path::Path;

use go_n3rdet::data::io::encode_jpeg;
use go_n3rdet::data::synth::{SynthOptions, build_scene, generate, render_scene};
use go_n3rdet::data::{Layout, arkit, classes, scannet};

fn opts(layout: Layout, seed: u64) -> SynthOptions {
    SynthOptions {
        scenes: 2,
        views: 5,
        seed,
        width: 64,
        height: 48,
        layout,
        splits: vec!["train".into(), "val".into()],
    }
}

fn max_mat_diff(a: &nalgebra::Matrix4<f64>, b: &nalgebra::Matrix4<f64>) -> f64 {
    (a - b).abs().max()
}

#[test]
fn scannet_layout_round_trips() {
    let dir = tempfile::tempdir().unwrap();
    let o = opts(Layout::Scannet, 3);
    let made = generate(dir.path(), &o, &|_, _| {}).unwrap();
    assert_eq!(
        scannet::read_split(dir.path(), "train").unwrap(),
        vec!["scene0000_00"]
    );
    assert_eq!(
        scannet::read_split(dir.path(), "val").unwrap(),
        vec!["scene0001_00"]
    );
    for s in &made {
        let r = scannet::read_scene(dir.path(), &s.name).unwrap();
        assert!(r.warnings.is_empty(), "{:?}", r.warnings);
        assert_eq!(r.frames.len(), o.views);
        assert_ne!(
            r.axis_align,
            nalgebra::Matrix4::identity(),
            "the alignment path must be exercised"
        );
        assert_eq!(r.axis_align, s.axis_align);
        // boxes: written as f64, read back bit for bit, labels through nyu40 ids
        assert_eq!(r.boxes, s.boxes);
        assert_eq!(r.classes.len(), 18);
        let views = render_scene(s, o.width, o.height);
        for (i, (f, cam)) in r.frames.iter().zip(&s.cameras).enumerate() {
            assert_eq!(f.camera.intrinsic, cam.intrinsic);
            assert!(
                max_mat_diff(&f.camera.cam_to_world, &cam.cam_to_world) < 1e-12,
                "pose {i}"
            );
            // depth: millimetre PNG, so exactly the rounded rendered depth
            let d = r.load_depth(i).unwrap().unwrap();
            for (got, want) in d.data.iter().zip(&views[i].depth.data) {
                assert_eq!(*got, ((*want as f64 * 1000.0).round() / 1000.0) as f32);
            }
            // colour: the decoded JPEG we wrote, bit for bit, and close to the rendered pixels
            let rgb = r.load_rgb(i).unwrap();
            let want = image::load_from_memory(&encode_jpeg(&views[i].rgb, 95))
                .unwrap()
                .to_rgb8();
            assert_eq!(rgb, want);
            let mse: f64 = rgb
                .as_raw()
                .iter()
                .zip(views[i].rgb.as_raw())
                .map(|(&a, &b)| (a as f64 - b as f64).powi(2))
                .sum::<f64>()
                / rgb.as_raw().len() as f64;
            assert!(
                10.0 * (255.0f64.powi(2) / mse.max(1e-9)).log10() > 30.0,
                "JPEG PSNR too low"
            );
        }
    }
}

#[test]
fn arkit_layout_round_trips() {
    let dir = tempfile::tempdir().unwrap();
    let o = opts(Layout::Arkit, 4);
    let made = generate(dir.path(), &o, &|_, _| {}).unwrap();
    assert_eq!(
        arkit::list_split(dir.path(), "Training").unwrap(),
        vec!["40000000"]
    );
    assert_eq!(
        arkit::list_split(dir.path(), "Validation").unwrap(),
        vec!["40000001"]
    );
    for s in &made {
        let r = arkit::read_scene(dir.path(), &s.name).unwrap();
        assert!(r.warnings.is_empty(), "{:?}", r.warnings);
        assert_eq!(r.classes.len(), 17);
        let want: Vec<_> = s
            .boxes
            .iter()
            .filter_map(|b| classes::arkit_of_scannet(b.label).map(|l| (b, l)))
            .collect();
        assert_eq!(r.boxes.len(), want.len());
        assert!(!want.is_empty());
        for (got, (b, l)) in r.boxes.iter().zip(&want) {
            assert_eq!(got.label, *l);
            for k in 0..3 {
                assert!(
                    (got.center[k] - b.center[k]).abs() < 1e-9
                        && (got.size[k] - b.size[k]).abs() < 1e-9
                );
            }
        }
        let views = render_scene(s, o.width, o.height);
        for (i, (f, cam)) in r.frames.iter().zip(&s.cameras).enumerate() {
            assert!(max_mat_diff(&f.camera.intrinsic, &cam.intrinsic) < 1e-12);
            assert!(
                max_mat_diff(&f.camera.cam_to_world, &cam.cam_to_world) < 1e-9,
                "pose {i}"
            );
            assert_eq!(
                r.load_rgb(i).unwrap(),
                views[i].rgb,
                "PNG colour is lossless"
            );
        }
    }
}

fn tree_bytes(root: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push((
                    p.strip_prefix(root).unwrap().display().to_string(),
                    std::fs::read(&p).unwrap(),
                ));
            }
        }
    }
    out.sort();
    out
}

#[test]
fn same_seed_gives_byte_identical_files() {
    for layout in [Layout::Scannet, Layout::Arkit] {
        let (a, b, c) = (
            tempfile::tempdir().unwrap(),
            tempfile::tempdir().unwrap(),
            tempfile::tempdir().unwrap(),
        );
        generate(a.path(), &opts(layout, 9), &|_, _| {}).unwrap();
        generate(b.path(), &opts(layout, 9), &|_, _| {}).unwrap();
        generate(c.path(), &opts(layout, 10), &|_, _| {}).unwrap();
        let (ta, tb, tc) = (
            tree_bytes(a.path()),
            tree_bytes(b.path()),
            tree_bytes(c.path()),
        );
        assert!(ta.len() > 10);
        assert_eq!(ta, tb);
        assert_ne!(ta, tc);
    }
}

#[test]
fn every_scannet_class_appears_within_a_few_scenes() {
    let o = SynthOptions {
        scenes: 6,
        views: 4,
        ..SynthOptions::default()
    };
    let mut seen = [false; 18];
    for i in 0..o.scenes {
        for b in build_scene(&o, i).boxes {
            seen[b.label] = true;
        }
    }
    let missing: Vec<&str> = (0..18)
        .filter(|&l| !seen[l])
        .map(|l| classes::SCANNET_CLASSES[l])
        .collect();
    assert!(missing.is_empty(), "classes never generated: {missing:?}");
}
