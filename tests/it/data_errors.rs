//! Bad input: each case gives a clear error naming the file and the problem (or, where the reference skips, a
//! warning), never a panic.

use std::path::{Path, PathBuf};

use go_n3rdet::data::io::encode_npy_f64;
use go_n3rdet::data::synth::{SynthOptions, generate};
use go_n3rdet::data::{Layout, arkit, scannet};

fn scannet_fixture() -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let o = SynthOptions {
        scenes: 1,
        views: 4,
        seed: 5,
        width: 32,
        height: 24,
        layout: Layout::Scannet,
        splits: vec!["train".into()],
    };
    generate(dir.path(), &o, &|_, _| {}).unwrap();
    let scene = dir.path().join("posed_images/scene0000_00");
    (dir, scene)
}

fn err_of(root: &Path) -> String {
    match scannet::read_scene(root, "scene0000_00") {
        Ok(_) => panic!("expected an error"),
        Err(e) => e.to_string(),
    }
}

fn assert_mentions(msg: &str, parts: &[&str]) {
    for p in parts {
        assert!(msg.contains(p), "error '{msg}' should mention '{p}'");
    }
}

#[test]
fn missing_directory_and_files() {
    let e = scannet::read_scene(Path::new("/nonexistent/data"), "scene0000_00")
        .unwrap_err()
        .to_string();
    assert_mentions(&e, &["/nonexistent/data", "not found"]);
    let (d, scene) = scannet_fixture();
    let e = scannet::read_scene(d.path(), "scene9999_00")
        .unwrap_err()
        .to_string();
    assert_mentions(&e, &["scene9999_00", "posed_images"]);
    std::fs::remove_file(scene.join("intrinsic.txt")).unwrap();
    assert_mentions(&err_of(d.path()), &["intrinsic.txt", "not found"]);
    let (d, _) = scannet_fixture();
    std::fs::remove_file(
        d.path()
            .join("scannet_instance_data/scene0000_00_aligned_bbox.npy"),
    )
    .unwrap();
    assert_mentions(
        &err_of(d.path()),
        &["scene0000_00_aligned_bbox.npy", "not found"],
    );
}

#[test]
fn corrupt_images() {
    let (d, scene) = scannet_fixture();
    std::fs::write(
        scene.join("00001.jpg"),
        b"\xff\xd8\xff\xe0 this is not a jpeg",
    )
    .unwrap();
    std::fs::write(scene.join("00002.png"), b"\x89PNG\r\n\x1a\n garbage").unwrap();
    let s = scannet::read_scene(d.path(), "scene0000_00").unwrap();
    assert!(s.load_rgb(0).is_ok());
    assert_mentions(
        &s.load_rgb(1).unwrap_err().to_string(),
        &["00001.jpg", "cannot decode"],
    );
    assert_mentions(
        &s.load_depth(2).unwrap_err().to_string(),
        &["00002.png", "cannot decode"],
    );
    // an 8-bit PNG where 16-bit depth is expected
    image::RgbImage::new(4, 4)
        .save(scene.join("00003.png"))
        .unwrap();
    assert_mentions(
        &s.load_depth(3).unwrap_err().to_string(),
        &["00003.png", "16-bit"],
    );
}

#[test]
fn truncated_npy() {
    let (d, _) = scannet_fixture();
    let p = d
        .path()
        .join("scannet_instance_data/scene0000_00_aligned_bbox.npy");
    let bytes = std::fs::read(&p).unwrap();
    std::fs::write(&p, &bytes[..bytes.len() - 20]).unwrap();
    assert_mentions(&err_of(d.path()), &["_aligned_bbox.npy", "truncated"]);
    std::fs::write(&p, b"not numpy at all").unwrap();
    assert_mentions(
        &err_of(d.path()),
        &["_aligned_bbox.npy", "not a valid .npy"],
    );
}

#[test]
fn non_finite_pose_is_skipped_with_a_warning() {
    let (d, scene) = scannet_fixture();
    std::fs::write(
        scene.join("00002.txt"),
        "1 0 0 nan\n0 1 0 0\n0 0 1 0\n0 0 0 1\n",
    )
    .unwrap();
    let s = scannet::read_scene(d.path(), "scene0000_00").unwrap();
    assert_eq!(s.frames.len(), 3);
    assert_eq!(s.warnings.len(), 1);
    assert_mentions(&s.warnings[0], &["00002.txt", "non-finite"]);
    assert!(s.frames.iter().all(|f| f.name != "00002"));
}

#[test]
fn singular_pose_and_bad_intrinsic() {
    let (d, scene) = scannet_fixture();
    std::fs::write(
        scene.join("00001.txt"),
        "0 0 0 1\n0 0 0 0\n0 0 0 0\n0 0 0 1\n",
    )
    .unwrap();
    assert_mentions(&err_of(d.path()), &["00001.txt", "singular"]);
    let (d, scene) = scannet_fixture();
    std::fs::write(
        scene.join("intrinsic.txt"),
        "0 0 16 0\n0 0 12 0\n0 0 1 0\n0 0 0 1\n",
    )
    .unwrap();
    assert_mentions(&err_of(d.path()), &["intrinsic.txt", "does not invert"]);
    std::fs::write(scene.join("intrinsic.txt"), "1 2 3\n").unwrap();
    assert_mentions(&err_of(d.path()), &["intrinsic.txt", "16 numbers"]);
}

#[test]
fn mismatched_frame_counts_and_empty_scene() {
    let (d, scene) = scannet_fixture();
    std::fs::remove_file(scene.join("00003.jpg")).unwrap();
    assert_mentions(
        &err_of(d.path()),
        &[
            "scene0000_00",
            "mismatched frame counts",
            "4 pose files",
            "3 colour images",
        ],
    );
    for i in 0..4 {
        let _ = std::fs::remove_file(scene.join(format!("{i:05}.jpg")));
        std::fs::remove_file(scene.join(format!("{i:05}.txt"))).unwrap();
    }
    assert_mentions(&err_of(d.path()), &["scene0000_00", "empty scene"]);
}

#[test]
fn bad_boxes() {
    let (d, _) = scannet_fixture();
    let p = d
        .path()
        .join("scannet_instance_data/scene0000_00_aligned_bbox.npy");
    std::fs::write(
        &p,
        encode_npy_f64(
            &[2, 7],
            &[0., 0., 1., 1., 1., 1., 5., 0., 0., 1., 0.5, 0., 1., 5.],
        ),
    )
    .unwrap();
    assert_mentions(
        &err_of(d.path()),
        &["_aligned_bbox.npy", "box 1", "non-positive size"],
    );
    std::fs::write(&p, encode_npy_f64(&[1, 7], &[0., 0., 1., 1., 1., 1., 99.])).unwrap();
    assert_mentions(
        &err_of(d.path()),
        &["_aligned_bbox.npy", "box 0", "not a nyu40 id"],
    );
    // a valid nyu40 id outside the 18 classes is dropped with a warning, as the reference does
    std::fs::write(
        &p,
        encode_npy_f64(
            &[2, 7],
            &[0., 0., 1., 1., 1., 1., 1., 0., 0., 1., 1., 1., 1., 5.],
        ),
    )
    .unwrap();
    let s = scannet::read_scene(d.path(), "scene0000_00").unwrap();
    assert_eq!(s.boxes.len(), 1);
    assert_eq!(s.boxes[0].label, 2); // nyu40 5 = chair
    assert_mentions(&s.warnings[0], &["dropped 1 boxes"]);
    std::fs::write(&p, encode_npy_f64(&[3], &[1., 2., 3.])).unwrap();
    assert_mentions(&err_of(d.path()), &["_aligned_bbox.npy", "(K, 7)"]);
}

#[test]
fn arkit_bad_inputs() {
    let dir = tempfile::tempdir().unwrap();
    let o = SynthOptions {
        scenes: 1,
        views: 3,
        seed: 6,
        width: 32,
        height: 24,
        layout: Layout::Arkit,
        splits: vec!["train".into()],
    };
    generate(dir.path(), &o, &|_, _| {}).unwrap();
    let sd = dir.path().join("Training/40000000");
    let ann = sd.join("40000000_3dod_annotation.json");
    let text = std::fs::read_to_string(&ann).unwrap();
    let bad = text.replacen("\"label\": \"", "\"label\": \"spaceship", 1);
    std::fs::write(&ann, bad).unwrap();
    let e = arkit::read_scene(dir.path(), "40000000")
        .unwrap_err()
        .to_string();
    assert_mentions(&e, &["_3dod_annotation.json", "unknown label", "spaceship"]);
    std::fs::write(&ann, text).unwrap();
    assert!(arkit::read_scene(dir.path(), "40000000").is_ok());
    let traj = sd.join("40000000_frames/lowres_wide.traj");
    let t = std::fs::read_to_string(&traj).unwrap();
    let mut lines: Vec<String> = t.lines().map(String::from).collect();
    lines[1] = format!(
        "{} nan 0 0 0 0 0",
        lines[1].split_whitespace().next().unwrap()
    );
    std::fs::write(&traj, lines.join("\n")).unwrap();
    let s = arkit::read_scene(dir.path(), "40000000").unwrap();
    assert_eq!(s.frames.len(), 2);
    assert_mentions(&s.warnings[0], &["lowres_wide.traj", "non-finite"]);
    std::fs::remove_file(&traj).unwrap();
    assert_mentions(
        &arkit::read_scene(dir.path(), "40000000")
            .unwrap_err()
            .to_string(),
        &["lowres_wide.traj", "cannot read"],
    );
    assert_mentions(
        &arkit::read_scene(dir.path(), "123")
            .unwrap_err()
            .to_string(),
        &["'123' not found"],
    );
}

#[test]
fn too_many_preview_views() {
    let (d, _) = scannet_fixture();
    let s = scannet::read_scene(d.path(), "scene0000_00").unwrap();
    let e = go_n3rdet::viz::preview::scene_preview(&s, 9)
        .err()
        .unwrap()
        .to_string();
    assert_mentions(&e, &["--views 9", "4 frames"]);
}
