//! What an ablation reports: one evaluated run, the rows aggregated over seeds (mean ± sample std), the
//! Markdown table and the bar chart.

use super::options::AblateOptions;
use super::options::pretrain_data_seed;
use super::rows::ROWS;
use crate::viz::Canvas;
use serde::{Deserialize, Serialize};

/// One evaluated run.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunResult {
    /// Row.
    pub row: String,
    /// Seed.
    pub seed: u64,
    /// Steps trained.
    pub steps: u64,
    /// mAP@0.25, mAP@0.5 on the held-out rooms.
    pub map: [f64; 2],
    /// mAR@0.25, mAR@0.5.
    pub mar: [f64; 2],
    /// Mean novel-view PSNR (dB), with a NeRF branch.
    pub psnr: Option<f64>,
    /// Median seconds per training step (from the run's log).
    pub seconds_per_step: f64,
    /// PEOM offsets after training on the first held-out room: mean |Δ| and its 50th / 95th percentiles in
    /// feature pixels, over the voxels' valid views.
    pub offsets: Option<[f64; 3]>,
    /// NeRF voxel opacity after training on the first held-out room: mean α and the share of α < 0.05 over
    /// the voxels some view sees.
    #[serde(default)]
    pub opacity: Option<[f64; 2]>,
    /// The gate that scaled the volume at step 0 (after `--init`, with the warm-up) on the first held-out room:
    /// its mean and the share below 0.05 over the voxels some view sees.
    #[serde(default)]
    pub gate_step0: Option<[f64; 2]>,
}

/// Aggregated row of the table.
#[derive(Clone, Debug, Serialize)]
pub struct RowSummary {
    /// Row name.
    pub row: String,
    /// What it is.
    pub about: String,
    /// Mean and sample standard deviation of mAP@0.25 over seeds.
    pub map25: [f64; 2],
    /// Mean and sample standard deviation of mAP@0.5.
    pub map50: [f64; 2],
    /// Per-seed mAP@0.25.
    pub seeds_map25: Vec<f64>,
    /// Per-seed mAP@0.5.
    pub seeds_map50: Vec<f64>,
    /// Mean PSNR over seeds.
    pub psnr: Option<f64>,
    /// Mean seconds per step.
    pub seconds_per_step: f64,
    /// Mean difference to the first row (mAP@0.25, mAP@0.5).
    pub delta: [f64; 2],
    /// Mean PEOM offset statistics over seeds (mean |Δ|, median, 95th percentile), feature pixels.
    pub offsets: Option<[f64; 3]>,
    /// Mean voxel-opacity statistics over seeds (mean α, share below 0.05).
    pub opacity: Option<[f64; 2]>,
    /// Per seed, the gate at step 0 (mean, share below 0.05).
    pub gate_step0: Vec<[f64; 2]>,
}

/// Mean and sample standard deviation (0 for one value).
pub fn mean_std(xs: &[f64]) -> [f64; 2] {
    let n = xs.len() as f64;
    if xs.is_empty() {
        return [f64::NAN, f64::NAN];
    }
    let m = xs.iter().sum::<f64>() / n;
    let var = if xs.len() > 1 {
        xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    [m, var.sqrt()]
}

/// The element-wise mean of fixed-size statistics, `None` for none.
fn mean_of<const K: usize>(v: &[[f64; K]]) -> Option<[f64; K]> {
    (!v.is_empty())
        .then(|| std::array::from_fn(|k| v.iter().map(|o| o[k]).sum::<f64>() / v.len() as f64))
}

/// Aggregates the runs per row (in the rows' order).
pub fn summarise(rows: &[String], results: &[RunResult]) -> Vec<RowSummary> {
    let mut out: Vec<RowSummary> = Vec::new();
    for name in rows {
        let rs: Vec<&RunResult> = results.iter().filter(|r| &r.row == name).collect();
        let m25: Vec<f64> = rs.iter().map(|r| r.map[0]).collect();
        let m50: Vec<f64> = rs.iter().map(|r| r.map[1]).collect();
        let psnrs: Vec<f64> = rs.iter().filter_map(|r| r.psnr).collect();
        let offs: Vec<[f64; 3]> = rs.iter().filter_map(|r| r.offsets).collect();
        let ops: Vec<[f64; 2]> = rs.iter().filter_map(|r| r.opacity).collect();
        let about = ROWS.iter().find(|r| r.name == name).map_or("", |r| r.about);
        let map25 = mean_std(&m25);
        let map50 = mean_std(&m50);
        let delta = out.first().map_or([0.0, 0.0], |f| {
            [map25[0] - f.map25[0], map50[0] - f.map50[0]]
        });
        out.push(RowSummary {
            row: name.clone(),
            about: about.into(),
            map25,
            map50,
            seeds_map25: m25,
            seeds_map50: m50,
            psnr: (!psnrs.is_empty()).then(|| mean_std(&psnrs)[0]),
            seconds_per_step: mean_std(&rs.iter().map(|r| r.seconds_per_step).collect::<Vec<_>>())
                [0],
            delta,
            offsets: mean_of(&offs),
            opacity: mean_of(&ops),
            gate_step0: rs.iter().filter_map(|r| r.gate_step0).collect(),
        });
    }
    out
}

pub(super) fn table_markdown(
    opts: &AblateOptions,
    rows: &[RowSummary],
    n_val: usize,
    gt: usize,
) -> String {
    let protocol = if opts.pretrain_steps > 0 {
        format!(
            "Protocol: pretrained start ({} detector-only steps on rooms of data seed {}), fine-tuned at the \
             reference's rates.",
            opts.pretrain_steps,
            pretrain_data_seed(opts.data_seed)
        )
    } else {
        "Protocol: from scratch at the base's rates.".to_string()
    };
    let mut md = format!(
        "# Ablation on held-out synthetic rooms\n\nBase `{}`, {} steps per run, seeds 0..{}, {} rooms ({} views each, \
         data seed {}), {} held out with {} GT boxes. Deltas are to the first row's means. {protocol}\n\n\
         Command: `go-n3rdet ablate --out {} --rows {} --seeds {} --steps {} --scenes {} --views {} --base {} --data-seed {} --pretrain-steps {}`\n\n\
         | row | mAP@0.25 | mAP@0.5 | Δ@0.25 | Δ@0.5 | per-seed @0.25 | per-seed @0.5 | PSNR | s/step | PEOM |Δ| mean / p50 / p95 (px) | α mean / share < 0.05 | gate at step 0, per seed (mean / share < 0.05) |\n\
         |---|---|---|---|---|---|---|---|---|---|---|---|\n",
        opts.base,
        opts.steps,
        opts.seeds - 1,
        opts.scenes,
        opts.views,
        opts.data_seed,
        n_val,
        gt,
        opts.out.display(),
        opts.rows.join(","),
        opts.seeds,
        opts.steps,
        opts.scenes,
        opts.views,
        opts.base,
        opts.data_seed,
        opts.pretrain_steps,
    );
    let list = |v: &[f64]| {
        v.iter()
            .map(|x| format!("{x:.3}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    for r in rows {
        md.push_str(&format!(
            "| {} | {:.3} ± {:.3} | {:.3} ± {:.3} | {:+.3} | {:+.3} | {} | {} | {} | {:.2} | {} | {} | {} |\n",
            r.row,
            r.map25[0],
            r.map25[1],
            r.map50[0],
            r.map50[1],
            r.delta[0],
            r.delta[1],
            list(&r.seeds_map25),
            list(&r.seeds_map50),
            r.psnr.map_or("–".into(), |p| format!("{p:.2}")),
            r.seconds_per_step,
            r.offsets
                .map_or("–".into(), |o| format!("{:.2} / {:.2} / {:.2}", o[0], o[1], o[2])),
            r.opacity
                .map_or("–".into(), |o| format!("{:.3} / {:.2}", o[0], o[1])),
            if r.gate_step0.is_empty() {
                "–".to_string()
            } else {
                r.gate_step0
                    .iter()
                    .map(|g| format!("{:.2} / {:.2}", g[0], g[1]))
                    .collect::<Vec<_>>()
                    .join(", ")
            },
        ));
    }
    md.push_str("\nRows:\n\n");
    for r in rows {
        md.push_str(&format!("- `{}`: {}\n", r.row, r.about));
    }
    md
}

/// Bars of the mean mAP@0.25 (dark) and mAP@0.5 (light) per row with every seed's value as a dot.
pub fn bar_chart(rows: &[RowSummary]) -> Canvas {
    let group = 90i64;
    let (l, t, b) = (60i64, 40i64, 60i64);
    let plot_h = 360i64;
    let w = (l + group * rows.len() as i64 + 40).max(420);
    let h = t + plot_h + b;
    let mut cv = Canvas::new(w as u32, h as u32, [255, 255, 255]);
    let black = [0, 0, 0];
    cv.text(
        l,
        12,
        "held-out mAP@0.25 (dark) and mAP@0.5 (light); dots: seeds",
        black,
        1,
    );
    let y_of = |v: f64| t + plot_h - (v.clamp(0.0, 1.0) * plot_h as f64).round() as i64;
    for k in 0..=5 {
        let v = k as f64 / 5.0;
        let y = y_of(v);
        cv.line(
            l as f64,
            y as f64,
            (w - 20) as f64,
            y as f64,
            [225, 225, 225],
            1,
        );
        cv.text(8, y - 4, &format!("{v:.1}"), black, 1);
    }
    cv.line(l as f64, t as f64, l as f64, (t + plot_h) as f64, black, 1);
    for (i, r) in rows.iter().enumerate() {
        let x0 = l + 10 + group * i as i64;
        for (k, (m, seeds, col)) in [
            (r.map25[0], &r.seeds_map25, [40, 90, 160]),
            (r.map50[0], &r.seeds_map50, [140, 180, 225]),
        ]
        .into_iter()
        .enumerate()
        {
            let bx = x0 + k as i64 * 34;
            if m.is_finite() {
                let y = y_of(m);
                cv.fill_rect(bx, y, 30, t + plot_h - y, col);
            }
            for (j, &s) in seeds.iter().enumerate() {
                let y = y_of(s);
                let cx = bx + 8 + 7 * (j as i64 % 3);
                cv.fill_rect(cx - 2, y - 2, 5, 5, [200, 40, 40]);
            }
        }
        // row name, wrapped on '-' so long names fit under their bars
        for (li, part) in r.row.split_inclusive('-').enumerate() {
            cv.text(x0, t + plot_h + 10 + 12 * li as i64, part, black, 1);
        }
    }
    cv
}
