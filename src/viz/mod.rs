//! Pictures for people: a small RGB canvas with lines, rectangles and bitmap text, class colours, and the
//! scene preview of `go-n3rdet show-scene`, loss plots, and prediction pictures.

pub mod font;
pub mod plot;
pub mod preview;

use image::{Rgb, RgbImage};

/// An RGB drawing surface.
pub struct Canvas {
    /// The pixels.
    pub img: RgbImage,
}

/// A distinct colour per class label (cycled beyond 18).
pub fn class_color(label: usize) -> [u8; 3] {
    const C: [[u8; 3]; 18] = [
        [230, 25, 75],
        [60, 180, 75],
        [255, 225, 25],
        [0, 130, 200],
        [245, 130, 48],
        [145, 30, 180],
        [70, 240, 240],
        [240, 50, 230],
        [210, 245, 60],
        [250, 190, 212],
        [0, 128, 128],
        [220, 190, 255],
        [170, 110, 40],
        [255, 250, 200],
        [128, 0, 0],
        [170, 255, 195],
        [128, 128, 0],
        [255, 215, 180],
    ];
    C[label % 18]
}

impl Canvas {
    /// A canvas filled with `bg`.
    pub fn new(w: u32, h: u32, bg: [u8; 3]) -> Self {
        Self {
            img: RgbImage::from_pixel(w.max(1), h.max(1), Rgb(bg)),
        }
    }
    /// Sets a pixel if it is inside.
    pub fn put(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as u32) < self.img.width() && (y as u32) < self.img.height() {
            self.img.put_pixel(x as u32, y as u32, Rgb(c));
        }
    }
    /// A line of the given thickness (Bresenham), clipped to the canvas.
    pub fn line(&mut self, x0: f64, y0: f64, x1: f64, y1: f64, c: [u8; 3], thick: i64) {
        if !(x0.is_finite() && y0.is_finite() && x1.is_finite() && y1.is_finite()) {
            return;
        }
        let lim = 1e5;
        let (x0, y0, x1, y1) = (
            x0.clamp(-lim, lim),
            y0.clamp(-lim, lim),
            x1.clamp(-lim, lim),
            y1.clamp(-lim, lim),
        );
        let n = ((x1 - x0).abs().max((y1 - y0).abs()).ceil() as i64).clamp(1, 20000);
        for i in 0..=n {
            let t = i as f64 / n as f64;
            let (x, y) = (
                (x0 + (x1 - x0) * t).round() as i64,
                (y0 + (y1 - y0) * t).round() as i64,
            );
            for dy in 0..thick {
                for dx in 0..thick {
                    self.put(x + dx - thick / 2, y + dy - thick / 2, c);
                }
            }
        }
    }
    /// A filled rectangle.
    pub fn fill_rect(&mut self, x0: i64, y0: i64, w: i64, h: i64, c: [u8; 3]) {
        for y in y0..y0 + h {
            for x in x0..x0 + w {
                self.put(x, y, c);
            }
        }
    }
    /// A rectangle outline.
    pub fn rect(&mut self, x0: f64, y0: f64, x1: f64, y1: f64, c: [u8; 3], thick: i64) {
        self.line(x0, y0, x1, y0, c, thick);
        self.line(x1, y0, x1, y1, c, thick);
        self.line(x1, y1, x0, y1, c, thick);
        self.line(x0, y1, x0, y0, c, thick);
    }
    /// Text in the 5x7 font, `scale` pixels per font pixel; returns the width drawn.
    pub fn text(&mut self, x: i64, y: i64, s: &str, c: [u8; 3], scale: i64) -> i64 {
        let mut cx = x;
        for ch in s.chars() {
            let g = font::glyph(ch);
            for (row, bits) in g.iter().enumerate() {
                for col in 0..5 {
                    if bits >> (4 - col) & 1 == 1 {
                        self.fill_rect(cx + col * scale, y + row as i64 * scale, scale, scale, c);
                    }
                }
            }
            cx += 6 * scale;
        }
        cx - x
    }
    /// Copies `src` with its top-left corner at (x, y).
    pub fn blit(&mut self, src: &RgbImage, x: i64, y: i64) {
        for (sx, sy, p) in src.enumerate_pixels() {
            self.put(x + sx as i64, y + sy as i64, p.0);
        }
    }
    /// Encodes as PNG and writes atomically.
    pub fn save_png(&self, path: &std::path::Path) -> crate::error::Result<()> {
        crate::data::io::write_atomic(path, &crate::data::io::encode_png(&self.img))
    }
}

/// A false-colour ramp for depth in [0, max] (near dark blue, far yellow), black for unknown (≤ 0).
pub fn depth_color(d: f32, max: f32) -> [u8; 3] {
    if d <= 0.0 || !d.is_finite() {
        return [0, 0, 0];
    }
    let t = (d / max.max(1e-3)).clamp(0.0, 1.0);
    let stops = [
        [20.0, 20.0, 90.0],
        [30.0, 140.0, 170.0],
        [120.0, 200.0, 80.0],
        [250.0, 230.0, 60.0],
    ];
    let x = t * 3.0;
    let i = (x.floor() as usize).min(2);
    let f = x - i as f32;
    let c = |k: usize| (stops[i][k] * (1.0 - f) + stops[i + 1][k] * f) as u8;
    [c(0), c(1), c(2)]
}

/// Ground truth and rendering of a target view side by side: RGB, rendered RGB, depth, rendered depth, with
/// PSNR and depth RMSE (`go-n3rdet render`, the demo report).
pub fn render_sheet(v: &crate::model::nerf::RenderedView, title: &str) -> Canvas {
    let (rows, cols) = v.grid;
    let scale = (320 / cols.max(1)).max(1) as i64;
    let (pw, ph) = (cols as i64 * scale, rows as i64 * scale);
    let pad = 8;
    let mut cv = Canvas::new(
        (4 * (pw + pad) + pad) as u32,
        (ph + 2 * pad + 40) as u32,
        [24, 24, 28],
    );
    cv.text(pad, 6, title, [230, 230, 230], 2);
    let max_d = v
        .gt_depth
        .iter()
        .chain(&v.depth)
        .fold(0.0f32, |a, &b| a.max(b));
    let to8 = |c: [f32; 3]| c.map(|x| (x.clamp(0.0, 1.0) * 255.0).round() as u8);
    type Pixel<'a> = Box<dyn Fn(usize) -> [u8; 3] + 'a>;
    let panels: [(&str, Pixel); 4] = [
        ("ground truth", Box::new(|i| to8(v.gt_rgb[i]))),
        ("rendered", Box::new(|i| to8(v.rgb[i]))),
        ("GT depth", Box::new(|i| depth_color(v.gt_depth[i], max_d))),
        (
            "rendered depth",
            Box::new(|i| depth_color(v.depth[i], max_d)),
        ),
    ];
    for (p, (name, f)) in panels.iter().enumerate() {
        let x0 = pad + p as i64 * (pw + pad);
        let y0 = 28;
        for r in 0..rows {
            for c in 0..cols {
                cv.fill_rect(
                    x0 + c as i64 * scale,
                    y0 + r as i64 * scale,
                    scale,
                    scale,
                    f(r * cols + c),
                );
            }
        }
        cv.text(x0, y0 + ph + 4, name, [200, 200, 200], 1);
    }
    cv.text(
        pad + 2 * (pw + pad),
        6,
        &format!("PSNR {:.2} dB  depth RMSE {:.3} m", v.psnr, v.depth_rmse),
        [230, 230, 230],
        1,
    );
    cv
}
