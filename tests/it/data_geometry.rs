//! Geometry of generated scenes, read back from disk: depth lifted with the poses lands on the generated
//! surfaces, pixels of each object lift into its GT box, and the axis-align matrix is applied exactly once.
#![allow(clippy::needless_range_loop)]

use go_n3rdet::data::synth::{SynthOptions, SynthScene, generate, render_scene};
use go_n3rdet::data::{Layout, Scene, scannet};
use go_n3rdet::geometry::Camera;
use nalgebra::{Matrix4, Vector3};

fn setup() -> (tempfile::TempDir, SynthScene, Scene, Vec<Vec<i32>>) {
    let dir = tempfile::tempdir().unwrap();
    let o = SynthOptions {
        scenes: 1,
        views: 8,
        seed: 21,
        width: 80,
        height: 60,
        layout: Layout::Scannet,
        splits: vec!["train".into()],
    };
    let s = generate(dir.path(), &o, &|_, _| {}).unwrap().remove(0);
    let r = scannet::read_scene(dir.path(), &s.name).unwrap();
    let inst = render_scene(&s, o.width, o.height)
        .into_iter()
        .map(|v| v.instance)
        .collect();
    (dir, s, r, inst)
}

/// Distance from p to the nearest generated surface (object parts and the room shell).
fn surface_distance(s: &SynthScene, p: &Vector3<f64>) -> f64 {
    let mut d = s.room.interior().surface_distance(p);
    for o in &s.room.objects {
        for part in &o.parts {
            d = d.min(part.aabb.surface_distance(p));
        }
    }
    d
}

fn lifted(scene: &Scene, i: usize, pose: &Matrix4<f64>) -> Vec<(usize, Vector3<f64>)> {
    let depth = scene.load_depth(i).unwrap().unwrap();
    let cam = Camera {
        intrinsic: scene.frames[i].camera.intrinsic,
        cam_to_world: *pose,
    };
    let mut out = Vec::new();
    for y in 0..depth.height {
        for x in 0..depth.width {
            let z = depth.at(x, y) as f64;
            if z > 0.0 {
                out.push((
                    y * depth.width + x,
                    cam.unproject(x as f64 + 0.5, y as f64 + 0.5, z),
                ));
            }
        }
    }
    out
}

#[test]
fn depth_maps_land_on_the_generated_surfaces() {
    let (_d, s, r, _) = setup();
    let mut worst: f64 = 0.0;
    let mut n = 0;
    for i in 0..r.frames.len() {
        for (_, p) in lifted(&r, i, &r.frames[i].camera.cam_to_world) {
            worst = worst.max(surface_distance(&s, &p));
            n += 1;
        }
    }
    assert!(n > 30_000, "too few depth pixels: {n}");
    // depth is stored in whole millimetres, so a lifted point is at most ~0.5 mm·(ray length / depth) off
    assert!(
        worst < 0.003,
        "a lifted depth point is {worst} m from every surface"
    );
}

#[test]
fn object_pixels_lift_into_their_gt_boxes() {
    let (_d, s, r, inst) = setup();
    let mut seen = vec![0usize; r.boxes.len()];
    for i in 0..r.frames.len() {
        for (px, p) in lifted(&r, i, &r.frames[i].camera.cam_to_world) {
            let k = inst[i][px];
            if k >= 0 {
                let b = r.boxes[k as usize].aabb();
                assert!(
                    b.contains(&p, 0.003),
                    "view {i} pixel {px}: point {p:?} outside box {k} {b:?}"
                );
                // and the box projects onto that pixel: inside the bounding rectangle of its projected corners
                let pr: Vec<(f64, f64, f64)> = b
                    .corners()
                    .iter()
                    .map(|c| r.frames[i].camera.project(c))
                    .collect();
                if pr.iter().all(|q| q.2 > 0.05) {
                    let (x, y) = ((px % 80) as f64 + 0.5, (px / 80) as f64 + 0.5);
                    let (u0, u1) = pr.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |a, q| {
                        (a.0.min(q.0), a.1.max(q.0))
                    });
                    let (v0, v1) = pr.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |a, q| {
                        (a.0.min(q.1), a.1.max(q.1))
                    });
                    assert!(
                        x >= u0 - 1.0 && x <= u1 + 1.0 && y >= v0 - 1.0 && y <= v1 + 1.0,
                        "pixel outside the projected box"
                    );
                }
                seen[k as usize] += 1;
            }
        }
    }
    assert!(
        seen.iter().filter(|&&c| c > 0).count() >= r.boxes.len() / 2,
        "most boxes should be in view: {seen:?}"
    );
    let _ = s;
}

#[test]
fn axis_align_matrix_is_applied_exactly_once() {
    let (_d, s, r, inst) = setup();
    let a = r.axis_align;
    assert!((a - Matrix4::identity()).abs().max() > 0.1);
    let a_inv = go_n3rdet::geometry::camera::rigid_inverse(&a);
    // fraction of object pixels that lift into their box for poses with A applied 0, 1 or 2 times
    let frac = |k: i32| {
        let (mut inside, mut total) = (0, 0);
        for i in 0..r.frames.len() {
            let pose = match k {
                0 => a_inv * r.frames[i].camera.cam_to_world,
                1 => r.frames[i].camera.cam_to_world,
                _ => a * r.frames[i].camera.cam_to_world,
            };
            for (px, p) in lifted(&r, i, &pose) {
                let id = inst[i][px];
                if id >= 0 {
                    total += 1;
                    inside += r.boxes[id as usize].aabb().contains(&p, 0.003) as usize;
                }
            }
        }
        inside as f64 / total.max(1) as f64
    };
    assert_eq!(frac(1), 1.0);
    assert!(
        frac(0) < 0.2,
        "without alignment the points should miss the boxes ({})",
        frac(0)
    );
    assert!(
        frac(2) < 0.2,
        "with double alignment the points should miss the boxes ({})",
        frac(2)
    );
    let _ = s;
}
