//! Line plots (loss curves): several named series over a shared x axis, log-scaled y, each smoothed by an
//! exponential moving average and drawn over its raw values in a lighter tint, with a legend.

use super::{Canvas, class_color};

/// Exponential moving average with factor `beta` (0: no smoothing), bias-corrected like TensorBoard's.
pub fn ema(ys: &[f64], beta: f64) -> Vec<f64> {
    let mut acc = 0.0;
    let mut out = Vec::with_capacity(ys.len());
    for (i, &y) in ys.iter().enumerate() {
        acc = beta * acc + (1.0 - beta) * y;
        out.push(acc / (1.0 - beta.powi(i as i32 + 1)));
    }
    out
}

fn fmt_tick(v: f64) -> String {
    if v >= 100.0 {
        format!("{v:.0}")
    } else if v >= 1.0 {
        format!("{v:.1}")
    } else {
        format!("{v:.2e}")
    }
}

/// Draws `series` (name, [(x, y)]) on a log-y plot; non-positive or non-finite values are skipped.
pub fn line_plot(series: &[(String, Vec<(f64, f64)>)], title: &str, smoothing: f64) -> Canvas {
    let (w, h) = (900i64, 520i64);
    let (l, r, t, b) = (90i64, 200i64, 40i64, 50i64);
    let mut cv = Canvas::new(w as u32, h as u32, [255, 255, 255]);
    let ok = |y: f64| y.is_finite() && y > 0.0;
    let pts = series.iter().flat_map(|s| s.1.iter()).filter(|p| ok(p.1));
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in pts {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y.log10());
        y1 = y1.max(y.log10());
    }
    cv.text(l, 12, title, [0, 0, 0], 2);
    if x0 > x1 {
        cv.text(l, h / 2, "no data", [120, 120, 120], 2);
        return cv;
    }
    if x1 - x0 < 1e-9 {
        x1 = x0 + 1.0;
    }
    if y1 - y0 < 1e-3 {
        y0 -= 0.5;
        y1 += 0.5;
    }
    let (pw, ph) = ((w - l - r) as f64, (h - t - b) as f64);
    let px = |x: f64| l as f64 + (x - x0) / (x1 - x0) * pw;
    let py = |y: f64| t as f64 + (1.0 - (y.log10() - y0) / (y1 - y0)) * ph;
    // axes, y ticks at decades and their halves, x ticks at five points
    let grey = [200, 200, 200];
    let black = [0, 0, 0];
    for k in (y0.floor() as i32)..=(y1.ceil() as i32) {
        for m in [1.0, 3.0] {
            let v = m * 10f64.powi(k);
            let lv = v.log10();
            if lv < y0 || lv > y1 {
                continue;
            }
            cv.line(l as f64, py(v), (w - r) as f64, py(v), grey, 1);
            cv.text(4, py(v) as i64 - 3, &fmt_tick(v), black, 1);
        }
    }
    for i in 0..=4 {
        let x = x0 + (x1 - x0) * i as f64 / 4.0;
        cv.line(px(x), (h - b) as f64, px(x), (h - b + 5) as f64, black, 1);
        cv.text(px(x) as i64 - 10, h - b + 10, &format!("{x:.0}"), black, 1);
    }
    cv.text(l + (w - l - r) / 2 - 12, h - 18, "step", black, 2);
    cv.rect(l as f64, t as f64, (w - r) as f64, (h - b) as f64, black, 1);
    for (i, (name, s)) in series.iter().enumerate() {
        let c = class_color(i);
        let light = [
            ((c[0] as u16 + 3 * 255) / 4) as u8,
            ((c[1] as u16 + 3 * 255) / 4) as u8,
            ((c[2] as u16 + 3 * 255) / 4) as u8,
        ];
        let good: Vec<(f64, f64)> = s.iter().copied().filter(|p| ok(p.1)).collect();
        let ys: Vec<f64> = good.iter().map(|p| p.1).collect();
        let sm = ema(&ys, smoothing);
        for k in 1..good.len() {
            cv.line(
                px(good[k - 1].0),
                py(ys[k - 1]),
                px(good[k].0),
                py(ys[k]),
                light,
                1,
            );
        }
        for k in 1..good.len() {
            cv.line(
                px(good[k - 1].0),
                py(sm[k - 1]),
                px(good[k].0),
                py(sm[k]),
                c,
                2,
            );
        }
        let ly = t + 10 + 20 * i as i64;
        cv.fill_rect(w - r + 15, ly, 14, 8, c);
        let last = sm
            .last()
            .map_or(String::new(), |v| format!(" {}", fmt_tick(*v)));
        cv.text(w - r + 35, ly, &format!("{name}{last}"), black, 1);
    }
    cv
}
