//! `go-n3rdet show-scene`: a contact sheet of views with the GT boxes' edges projected onto them, and a
//! bird's-eye plot of the boxes and the camera path, so a person can see at a glance that geometry and labels
//! line up. The same sheet with predicted boxes over the GT is what `go-n3rdet predict` draws.

use nalgebra::{Vector3, Vector4};

use crate::data::scene::Scene;
use crate::error::{Error, Result};
use crate::geometry::{Aabb, Camera};
use crate::model::head::Detection;
use crate::viz::{Canvas, class_color};

/// A box to draw: extent, colour and line thickness.
#[derive(Clone, Copy, Debug)]
pub struct DrawBox {
    /// Extent.
    pub aabb: Aabb,
    /// Colour.
    pub color: [u8; 3],
    /// Line thickness in canvas pixels.
    pub thick: i64,
}

/// Draws the edges of a 3D box projected by `cam` onto a canvas region at offset (ox, oy) with pixel `scale`
/// (image pixels to canvas pixels). Edges are clipped to the near plane z = 0.05 m.
pub fn draw_box_edges(
    cv: &mut Canvas,
    cam: &Camera,
    bx: &DrawBox,
    ox: f64,
    oy: f64,
    scale: f64,
    region: (f64, f64),
) {
    let (b, color, thick) = (&bx.aabb, bx.color, bx.thick);
    let w2c = cam.world_to_cam();
    let (fx, fy, cx, cy) = cam.fxfycxcy();
    let corners = b.corners();
    let cc: Vec<Vector3<f64>> = corners
        .iter()
        .map(|p| {
            let c = w2c * Vector4::new(p.x, p.y, p.z, 1.0);
            Vector3::new(c.x, c.y, c.z)
        })
        .collect();
    let near = 0.05;
    for &(i, j) in Aabb::EDGES.iter() {
        let (mut a, mut bb) = (cc[i], cc[j]);
        if a.z < near && bb.z < near {
            continue;
        }
        if a.z < near {
            a = a + (bb - a) * ((near - a.z) / (bb.z - a.z));
        } else if bb.z < near {
            bb = bb + (a - bb) * ((near - bb.z) / (a.z - bb.z));
        }
        let pa = (fx * a.x / a.z + cx, fy * a.y / a.z + cy);
        let pb = (fx * bb.x / bb.z + cx, fy * bb.y / bb.z + cy);
        // clip by sampling inside the region only
        let n = 200;
        let mut last: Option<(f64, f64)> = None;
        for k in 0..=n {
            let t = k as f64 / n as f64;
            let (u, v) = (pa.0 + (pb.0 - pa.0) * t, pa.1 + (pb.1 - pa.1) * t);
            let inside = u >= 0.0 && v >= 0.0 && u < region.0 && v < region.1;
            if inside {
                if let Some((lu, lv)) = last {
                    cv.line(
                        ox + lu * scale,
                        oy + lv * scale,
                        ox + u * scale,
                        oy + v * scale,
                        color,
                        thick,
                    );
                }
                last = Some((u, v));
            } else {
                last = None;
            }
        }
    }
}

/// Renders the preview of `scene` using `views` evenly spaced frames.
pub fn scene_preview(scene: &Scene, views: usize) -> Result<Canvas> {
    if views == 0 {
        return Err(Error::msg("show-scene: --views must be at least 1"));
    }
    if views > scene.frames.len() {
        return Err(Error::msg(format!(
            "show-scene: --views {views} is larger than the {} frames of scene {}",
            scene.frames.len(),
            scene.name
        )));
    }
    let idx: Vec<usize> = (0..views).map(|i| i * scene.frames.len() / views).collect();
    let boxes: Vec<DrawBox> = scene
        .boxes
        .iter()
        .map(|b| DrawBox {
            aabb: b.aabb(),
            color: class_color(b.label),
            thick: 2,
        })
        .collect();
    let mut labels: Vec<usize> = scene.boxes.iter().map(|b| b.label).collect();
    labels.sort_unstable();
    labels.dedup();
    let title = format!(
        "{}  {} frames  {} boxes",
        scene.name,
        scene.frames.len(),
        scene.boxes.len()
    );
    sheet(scene, &idx, &boxes, &title, &labels)
}

/// The sheet of `go-n3rdet predict`: GT boxes thin and white, detections with score >= `min_score` in their
/// class colours, on the frames `frames` and in the bird's-eye plot.
pub fn detection_sheet(
    scene: &Scene,
    frames: &[usize],
    dets: &[Detection],
    min_score: f64,
) -> Result<Canvas> {
    if let Some(&f) = frames.iter().find(|&&f| f >= scene.frames.len()) {
        return Err(Error::msg(format!("scene {} has no frame {f}", scene.name)));
    }
    let shown: Vec<&Detection> = dets.iter().filter(|d| d.score >= min_score).collect();
    let mut boxes: Vec<DrawBox> = scene
        .boxes
        .iter()
        .map(|b| DrawBox {
            aabb: b.aabb(),
            color: [235, 235, 235],
            thick: 1,
        })
        .collect();
    boxes.extend(shown.iter().map(|d| DrawBox {
        aabb: Aabb::from_center_size(d.center, d.size),
        color: class_color(d.label),
        thick: 2,
    }));
    let mut labels: Vec<usize> = shown.iter().map(|d| d.label).collect();
    labels.sort_unstable();
    labels.dedup();
    let title = format!(
        "{}  GT {} (white)  detections {} with score >= {min_score}",
        scene.name,
        scene.boxes.len(),
        shown.len()
    );
    sheet(scene, frames, &boxes, &title, &labels)
}

/// Thumbnails of frames `idx` with `boxes` projected, the bird's-eye plot and a legend of `labels`.
fn sheet(
    scene: &Scene,
    idx: &[usize],
    boxes: &[DrawBox],
    title: &str,
    labels: &[usize],
) -> Result<Canvas> {
    let views = idx.len();
    let imgs: Vec<image::RgbImage> = idx
        .iter()
        .map(|&i| scene.load_rgb(i))
        .collect::<Result<_>>()?;
    // thumbnails at most 320 wide
    let (w0, h0) = (imgs[0].width() as f64, imgs[0].height() as f64);
    let scale = (320.0 / w0).min(1.0);
    let (tw, th) = ((w0 * scale).round() as i64, (h0 * scale).round() as i64);
    let cols = views.min(3) as i64;
    let rows = (views as i64 + cols - 1) / cols;
    let pad = 6;
    let bev = (rows * (th + pad)).max(360) - pad;
    let legend_w = 150;
    let width = cols * (tw + pad) + bev + pad + legend_w + pad;
    let height = (rows * (th + pad) + pad).max(bev + 2 * pad) + 18;
    let mut cv = Canvas::new(width as u32, height as u32, [24, 24, 28]);
    cv.text(pad, 4, title, [230, 230, 230], 2);
    let top = 22;
    for (k, (&fi, img)) in idx.iter().zip(&imgs).enumerate() {
        let (r, c) = (k as i64 / cols, k as i64 % cols);
        let (ox, oy) = (pad + c * (tw + pad), top + r * (th + pad));
        let thumb = image::imageops::resize(
            img,
            tw as u32,
            th as u32,
            image::imageops::FilterType::Triangle,
        );
        cv.blit(&thumb, ox, oy);
        let cam = &scene.frames[fi].camera;
        for b in boxes {
            draw_box_edges(&mut cv, cam, b, ox as f64, oy as f64, scale, (w0, h0));
        }
        cv.text(ox + 3, oy + 3, &scene.frames[fi].name, [255, 255, 255], 1);
    }
    // bird's-eye view
    let bx0 = pad + cols * (tw + pad);
    draw_bev(&mut cv, scene, boxes, bx0, top, bev, idx);
    // legend
    let lx = bx0 + bev + pad;
    let mut ly = top;
    for &l in labels {
        cv.fill_rect(lx, ly, 10, 10, class_color(l));
        let name = scene.classes.get(l).map(String::as_str).unwrap_or("?");
        cv.text(lx + 14, ly + 2, name, [220, 220, 220], 1);
        ly += 14;
    }
    Ok(cv)
}

/// The bird's-eye plot: boxes as footprints in class colours, cameras as dots with a heading tick.
fn draw_bev(
    cv: &mut Canvas,
    scene: &Scene,
    boxes: &[DrawBox],
    x0: i64,
    y0: i64,
    size: i64,
    highlight: &[usize],
) {
    cv.fill_rect(x0, y0, size, size, [40, 40, 46]);
    let mut pts: Vec<[f64; 2]> = scene
        .frames
        .iter()
        .map(|f| [f.camera.center().x, f.camera.center().y])
        .collect();
    for b in &scene.boxes {
        let a = b.aabb();
        pts.push([a.min[0], a.min[1]]);
        pts.push([a.max[0], a.max[1]]);
    }
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in &pts {
        for i in 0..2 {
            lo[i] = lo[i].min(p[i]);
            hi[i] = hi[i].max(p[i]);
        }
    }
    let span = (hi[0] - lo[0]).max(hi[1] - lo[1]).max(1e-3) * 1.1;
    let mid = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0];
    let s = size as f64 / span;
    // world x to the right, world y up
    let map = |x: f64, y: f64| {
        (
            x0 as f64 + size as f64 / 2.0 + (x - mid[0]) * s,
            y0 as f64 + size as f64 / 2.0 - (y - mid[1]) * s,
        )
    };
    // 1 m grid
    let (gx0, gx1) = (
        (mid[0] - span / 2.0).floor() as i64,
        (mid[0] + span / 2.0).ceil() as i64,
    );
    for g in gx0..=gx1 {
        let (a, b) = (
            map(g as f64, mid[1] - span / 2.0),
            map(g as f64, mid[1] + span / 2.0),
        );
        cv.line(
            a.0,
            a.1.min(b.1).max(y0 as f64),
            b.0,
            a.1.max(b.1).min((y0 + size - 1) as f64),
            [55, 55, 62],
            1,
        );
        let (c, d) = (
            map(mid[0] - span / 2.0, g as f64 - mid[0] + mid[1]),
            map(mid[0] + span / 2.0, g as f64 - mid[0] + mid[1]),
        );
        if c.1 >= y0 as f64 && c.1 < (y0 + size) as f64 {
            cv.line(
                c.0.max(x0 as f64),
                c.1,
                d.0.min((x0 + size - 1) as f64),
                d.1,
                [55, 55, 62],
                1,
            );
        }
    }
    for b in boxes {
        let a = b.aabb;
        let (p, q) = (map(a.min[0], a.min[1]), map(a.max[0], a.max[1]));
        cv.rect(p.0, p.1, q.0, q.1, b.color, b.thick);
    }
    let mut prev: Option<(f64, f64)> = None;
    for (i, f) in scene.frames.iter().enumerate() {
        let c = f.camera.center();
        let p = map(c.x, c.y);
        if let Some(q) = prev {
            cv.line(q.0, q.1, p.0, p.1, [110, 110, 120], 1);
        }
        prev = Some(p);
        let dir = f.camera.rotation() * Vector3::new(0.0, 0.0, 1.0);
        let h = map(c.x + 0.35 * dir.x, c.y + 0.35 * dir.y);
        let col = if highlight.contains(&i) {
            [255, 255, 255]
        } else {
            [150, 150, 160]
        };
        cv.line(p.0, p.1, h.0, h.1, col, 1);
        cv.fill_rect(p.0 as i64 - 1, p.1 as i64 - 1, 3, 3, col);
    }
    cv.text(x0 + 4, y0 + size - 12, "BEV 1M GRID", [160, 160, 170], 1);
}
