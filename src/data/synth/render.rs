//! Ray casting of a synthetic room: one ray per pixel centre, the nearest surface among the room's inside
//! faces and the objects' boxes, simple Lambert + headlight shading of procedural textures, and camera-z
//! depth. Rows are rendered in parallel; the result depends only on the inputs.

use image::RgbImage;
use nalgebra::Vector3;
use rayon::prelude::*;

use crate::data::io::DepthMap;
use crate::data::synth::room::{Material, Pattern, Room};
use crate::geometry::Camera;

/// A rendered view: colour, depth (metres along the camera z axis) and the object index seen at each pixel
/// (-1 for walls, floor and ceiling).
pub struct RenderedView {
    /// Colour image.
    pub rgb: RgbImage,
    /// Depth map.
    pub depth: DepthMap,
    /// Object index per pixel, row-major; -1 where the room shell is seen.
    pub instance: Vec<i32>,
}

fn hash(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

fn cell_hash(seed: u32, a: i64, b: i64) -> f32 {
    let h = hash(
        (seed as u64) << 40
            ^ (a as u64).wrapping_mul(0x1000_0000_01B3)
            ^ (b as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F),
    );
    (h >> 40) as f32 / (1u64 << 24) as f32
}

fn mix(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [0, 1, 2].map(|i| a[i] * (1.0 - t) + b[i] * t)
}

/// The material colour at in-plane coordinates (u, v) of a face.
fn texture(m: &Material, u: f64, v: f64) -> [f32; 3] {
    let s = m.scale.max(1e-3) as f64;
    let (a, b) = ((u / s).floor() as i64, (v / s).floor() as i64);
    match m.pattern {
        Pattern::Plain => m.base,
        Pattern::Checker => {
            if (a + b).rem_euclid(2) == 0 {
                m.base
            } else {
                m.alt
            }
        }
        Pattern::Stripes => {
            if a.rem_euclid(2) == 0 {
                m.base
            } else {
                m.alt
            }
        }
        Pattern::Planks => {
            let t = cell_hash(m.seed, a, 0);
            let seam = (u / s).fract().abs() < 0.04;
            if seam {
                mix(m.alt, [0.1, 0.08, 0.06], 0.5)
            } else {
                mix(m.base, m.alt, t)
            }
        }
        Pattern::Noise => mix(m.base, m.alt, cell_hash(m.seed, a, b)),
    }
}

/// In-plane texture coordinates of point p on a face whose normal is along `axis`.
fn face_uv(p: &Vector3<f64>, axis: usize) -> (f64, f64) {
    match axis {
        0 => (p.y, p.z),
        1 => (p.x, p.z),
        _ => (p.x, p.y),
    }
}

const LIGHT: [f64; 3] = [0.32, 0.45, 0.83];

fn shade(c: [f32; 3], normal: &Vector3<f64>, view: &Vector3<f64>) -> [u8; 3] {
    let l = Vector3::new(LIGHT[0], LIGHT[1], LIGHT[2]).normalize();
    let lam = normal.dot(&l).max(0.0);
    let head = normal.dot(&(-view)).abs();
    let k = (0.3 + 0.45 * lam + 0.3 * head) as f32;
    c.map(|v| (v * k * 255.0).round().clamp(0.0, 255.0) as u8)
}

/// Traces one ray: (ray parameter t, colour, object index or -1). `d` need not be normalised.
pub fn trace(room: &Room, o: &Vector3<f64>, d: &Vector3<f64>) -> Option<(f64, [u8; 3], i32)> {
    let dn = d.normalize();
    let mut best_t = f64::INFINITY;
    let mut best: Option<([f32; 3], Vector3<f64>, i32)> = None;
    for (oi, obj) in room.objects.iter().enumerate() {
        for part in &obj.parts {
            if let Some((t0, _t1, axis)) = part.aabb.ray_hit(o, d)
                && t0 > 1e-6
                && t0 < best_t
            {
                best_t = t0;
                let p = o + d * t0;
                let mut n = Vector3::zeros();
                n[axis] = -d[axis].signum();
                let (u, v) = face_uv(&p, axis);
                best = Some((texture(&part.material, u, v), n, oi as i32));
            }
        }
    }
    // the room shell: the exit point of the interior box
    let shell = room.interior();
    if let Some((_t0, t1, _)) = shell.ray_hit(o, d)
        && t1 > 1e-6
        && t1 < best_t
    {
        // exit face: the axis where the exit happens
        let p = o + d * t1;
        let mut axis = 0;
        let mut bestd = f64::INFINITY;
        for i in 0..3 {
            let dd = (p[i] - shell.min[i]).abs().min((p[i] - shell.max[i]).abs());
            if dd < bestd {
                bestd = dd;
                axis = i;
            }
        }
        let mut n = Vector3::zeros();
        n[axis] = -d[axis].signum();
        let (u, v) = face_uv(&p, axis);
        let mat = match axis {
            2 if d.z < 0.0 => &room.floor,
            2 => &room.ceiling,
            0 if d.x > 0.0 => &room.walls[1],
            0 => &room.walls[3],
            _ if d.y > 0.0 => &room.walls[2],
            _ => &room.walls[0],
        };
        best_t = t1;
        best = Some((texture(mat, u, v), n, -1));
    }
    best.map(|(c, n, id)| (best_t, shade(c, &n, &dn), id))
}

/// Renders a view of `room` from `camera` at `width` x `height`.
pub fn render_view(room: &Room, camera: &Camera, width: usize, height: usize) -> RenderedView {
    let o = camera.center();
    let rows: Vec<(Vec<u8>, Vec<f32>, Vec<i32>)> = (0..height)
        .into_par_iter()
        .map(|y| {
            let mut rgb = Vec::with_capacity(width * 3);
            let mut dep = Vec::with_capacity(width);
            let mut ins = Vec::with_capacity(width);
            for x in 0..width {
                // direction with camera-frame z = 1, so the ray parameter is the camera depth
                let d = camera.ray_dir(x as f64 + 0.5, y as f64 + 0.5);
                match trace(room, &o, &d) {
                    Some((t, c, id)) => {
                        rgb.extend_from_slice(&c);
                        dep.push(t as f32);
                        ins.push(id);
                    }
                    None => {
                        rgb.extend_from_slice(&[0, 0, 0]);
                        dep.push(0.0);
                        ins.push(-1);
                    }
                }
            }
            (rgb, dep, ins)
        })
        .collect();
    let mut rgb = Vec::with_capacity(width * height * 3);
    let mut depth = Vec::with_capacity(width * height);
    let mut instance = Vec::with_capacity(width * height);
    for (r, d, i) in rows {
        rgb.extend(r);
        depth.extend(d);
        instance.extend(i);
    }
    RenderedView {
        rgb: RgbImage::from_raw(width as u32, height as u32, rgb).expect("image size"),
        depth: DepthMap {
            width,
            height,
            data: depth,
        },
        instance,
    }
}
