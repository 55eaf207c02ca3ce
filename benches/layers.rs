//! Per-layer throughput: every distinct convolution of the ResNet-18 piece (20x3x120x160) and of the 64-channel
//! IndoorImVoxelNeck piece (40x40x16) of `benches/detector.rs`, timed alone in its three GEMM passes (forward,
//! input gradient dX, weight gradient dW) on the threads rayon has, against the packed GEMM's own throughput at
//! a large conv-shaped product measured in the same run, and beside each conv the GEMM of its m x n x k alone
//! (the difference is what the conv's glue costs). Prints the README's markdown table.
//!
//! Run: `cargo bench --bench layers` (under a minute; `-- resnet18` or `-- neck` for one piece, `-- "layer4 3x3"`
//! for the convs whose name contains it; `-- resnet50` for ResNet-50's convs, not in the default run).
//! Each figure is the median of at least 3 calls and 0.5 s, after one warm-up call. `-- --ab-direct` (with or
//! without a filter) instead times each conv's forward and dX on the im2col and the direct path in turn,
//! `-- --ab-broadcast` its forward, dX and dW on the im2col and the broadcast path (the other special path
//! forbidden in both).

use std::hint::black_box;
use std::time::Instant;

use go_n3rdet::kernels::conv::{
    ConvGeom, conv_backward_data, conv_backward_weight, conv_forward,
    runs_broadcast_weight_gradient, runs_direct, set_thread_broadcast_conv, set_thread_direct_conv,
};
use go_n3rdet::kernels::gemm::Kernel;
use go_n3rdet::kernels::gemm::{gemm, gemm_par};
use go_n3rdet::{SeededRng, Tensor};

/// Large freed buffers are reused instead of being returned to the system (`kernels::alloc`).
#[global_allocator]
static GLOBAL: go_n3rdet::kernels::alloc::RecyclingAllocator =
    go_n3rdet::kernels::alloc::RecyclingAllocator;

/// One conv of a piece: its name, how often the piece runs it, and its geometry (input size, kernel, stride);
/// `frozen` convs (ResNet stem and layer1) run forward only.
struct Layer {
    name: &'static str,
    count: usize,
    n: usize,
    cin: usize,
    cout: usize,
    ins: [usize; 3],
    k: usize,
    stride: usize,
    frozen: bool,
}

fn layer(
    name: &'static str,
    count: usize,
    (n, cin, cout): (usize, usize, usize),
    ins: [usize; 3],
    (k, stride): (usize, usize),
    frozen: bool,
) -> Layer {
    Layer {
        name,
        count,
        n,
        cin,
        cout,
        ins,
        k,
        stride,
        frozen,
    }
}

/// ResNet-18 on 20 images of 120x160, stem and layer1 frozen (as the piece and the presets).
fn resnet18() -> Vec<Layer> {
    let l = |name, count, c: (usize, usize), hw: [usize; 2], ks, frozen| {
        layer(name, count, (20, c.0, c.1), [1, hw[0], hw[1]], ks, frozen)
    };
    vec![
        l("conv1 (stem) 7x7/2", 1, (3, 64), [120, 160], (7, 2), true),
        l("layer1 3x3", 4, (64, 64), [30, 40], (3, 1), true),
        l(
            "layer2.0.conv1 3x3/2",
            1,
            (64, 128),
            [30, 40],
            (3, 2),
            false,
        ),
        l("layer2 3x3", 3, (128, 128), [15, 20], (3, 1), false),
        l(
            "layer2 downsample 1x1/2",
            1,
            (64, 128),
            [30, 40],
            (1, 2),
            false,
        ),
        l(
            "layer3.0.conv1 3x3/2",
            1,
            (128, 256),
            [15, 20],
            (3, 2),
            false,
        ),
        l("layer3 3x3", 3, (256, 256), [8, 10], (3, 1), false),
        l(
            "layer3 downsample 1x1/2",
            1,
            (128, 256),
            [15, 20],
            (1, 2),
            false,
        ),
        l(
            "layer4.0.conv1 3x3/2",
            1,
            (256, 512),
            [8, 10],
            (3, 2),
            false,
        ),
        l("layer4 3x3", 3, (512, 512), [4, 5], (3, 1), false),
        l(
            "layer4 downsample 1x1/2",
            1,
            (256, 512),
            [8, 10],
            (1, 2),
            false,
        ),
    ]
}

/// ResNet-50's convs on 8 images of 360x480 (the paper presets' backbone; stem and layer1 frozen): the 3x3s,
/// then the 1x1s (layer1's first block reads 64 channels, not 256: listed as the other two).
fn resnet50() -> Vec<Layer> {
    let l = |name, count, c: (usize, usize), hw: [usize; 2], ks, frozen| {
        layer(name, count, (8, c.0, c.1), [1, hw[0], hw[1]], ks, frozen)
    };
    vec![
        l(
            "r50 conv1 (stem) 7x7/2",
            1,
            (3, 64),
            [360, 480],
            (7, 2),
            true,
        ),
        l("r50 layer1 3x3", 3, (64, 64), [90, 120], (3, 1), true),
        l(
            "r50 layer2.0 3x3/2",
            1,
            (128, 128),
            [90, 120],
            (3, 2),
            false,
        ),
        l("r50 layer2 3x3", 3, (128, 128), [45, 60], (3, 1), false),
        l("r50 layer3.0 3x3/2", 1, (256, 256), [45, 60], (3, 2), false),
        l("r50 layer3 3x3", 5, (256, 256), [23, 30], (3, 1), false),
        l("r50 layer4.0 3x3/2", 1, (512, 512), [23, 30], (3, 2), false),
        l("r50 layer4 3x3", 2, (512, 512), [12, 15], (3, 1), false),
        l("r50 layer1 1x1 in", 3, (256, 64), [90, 120], (1, 1), true),
        l("r50 layer1 1x1 out", 3, (64, 256), [90, 120], (1, 1), true),
        l(
            "r50 layer2.0 1x1 in",
            1,
            (256, 128),
            [90, 120],
            (1, 1),
            false,
        ),
        l("r50 layer2 1x1 in", 3, (512, 128), [45, 60], (1, 1), false),
        l("r50 layer2 1x1 out", 4, (128, 512), [45, 60], (1, 1), false),
        l(
            "r50 layer2 downsample 1x1/2",
            1,
            (256, 512),
            [90, 120],
            (1, 2),
            false,
        ),
        l(
            "r50 layer3.0 1x1 in",
            1,
            (512, 256),
            [45, 60],
            (1, 1),
            false,
        ),
        l("r50 layer3 1x1 in", 5, (1024, 256), [23, 30], (1, 1), false),
        l(
            "r50 layer3 1x1 out",
            6,
            (256, 1024),
            [23, 30],
            (1, 1),
            false,
        ),
        l(
            "r50 layer3 downsample 1x1/2",
            1,
            (512, 1024),
            [45, 60],
            (1, 2),
            false,
        ),
        l(
            "r50 layer4.0 1x1 in",
            1,
            (1024, 512),
            [23, 30],
            (1, 1),
            false,
        ),
        l("r50 layer4 1x1 in", 2, (2048, 512), [12, 15], (1, 1), false),
        l(
            "r50 layer4 1x1 out",
            3,
            (512, 2048),
            [12, 15],
            (1, 1),
            false,
        ),
        l(
            "r50 layer4 downsample 1x1/2",
            1,
            (1024, 2048),
            [23, 30],
            (1, 2),
            false,
        ),
    ]
}

/// The 64 -> 64 IndoorImVoxelNeck on one 40x40x16 volume (its transposed convs are not listed: each is the
/// input-gradient pass of a 2x2x2 / 2 conv).
fn neck64() -> Vec<Layer> {
    let l =
        |name, count, c: (usize, usize), ins, ks| layer(name, count, (1, c.0, c.1), ins, ks, false);
    vec![
        l(
            "64→64 3³ (down0, up0, out0)",
            4,
            (64, 64),
            [40, 40, 16],
            (3, 1),
        ),
        l(
            "down1.conv0 64→128 3³/2",
            1,
            (64, 128),
            [40, 40, 16],
            (3, 2),
        ),
        l(
            "down1 downsample 64→128 1³/2",
            1,
            (64, 128),
            [40, 40, 16],
            (1, 2),
        ),
        l(
            "128→128 3³ (down1, up1)",
            2,
            (128, 128),
            [20, 20, 8],
            (3, 1),
        ),
        l("out1 128→64 3³", 1, (128, 64), [20, 20, 8], (3, 1)),
        l(
            "down2.conv0 128→256 3³/2",
            1,
            (128, 256),
            [20, 20, 8],
            (3, 2),
        ),
        l(
            "down2 downsample 128→256 1³/2",
            1,
            (128, 256),
            [20, 20, 8],
            (1, 2),
        ),
        l("down2.conv1 256→256 3³", 1, (256, 256), [10, 10, 4], (3, 1)),
        l("out2 256→64 3³", 1, (256, 64), [10, 10, 4], (3, 1)),
    ]
}

/// Median seconds of `f` (one warm-up call, then at least 3 calls and 0.5 s).
fn time(mut f: impl FnMut()) -> f64 {
    f();
    let (mut ts, start) = (Vec::new(), Instant::now());
    while ts.len() < 3 || start.elapsed().as_secs_f64() < 0.5 {
        let t = Instant::now();
        f();
        ts.push(t.elapsed().as_secs_f64());
    }
    ts.sort_by(f64::total_cmp);
    ts[ts.len() / 2]
}

fn rand(len: usize, seed: u64) -> Vec<f32> {
    Tensor::<f32>::rand_uniform(&[len], -1.0, 1.0, &mut SeededRng::new(seed)).to_vec()
}

/// GFLOP/s of the packed GEMM alone at m x n x k (row-major A and B).
fn gemm_rate(m: usize, n: usize, k: usize) -> f64 {
    let (a, b) = (rand(m * k, 1), rand(k * n, 2));
    let mut c = vec![0.0f32; m * n];
    let par = gemm_par();
    let s = time(|| gemm(m, n, k, &a, false, &b, false, &mut c, false, 1.0, par));
    2.0 * (m * n * k) as f64 / s / 1e9
}

/// The geometry of a layer's conv (2D rows have depth 1), with its input, weight and output-gradient data.
fn setup(l: &Layer) -> (ConvGeom, Vec<f32>, Vec<f32>, Vec<f32>) {
    let p = l.k / 2;
    let (k3, s3, p3) = if l.ins[0] == 1 {
        ([1, l.k, l.k], [1, l.stride, l.stride], [0, p, p])
    } else {
        ([l.k; 3], [l.stride; 3], [p; 3])
    };
    let g = ConvGeom::new(l.n, l.cin, l.cout, l.ins, k3, s3, p3);
    let x = rand(l.n * l.cin * g.p_in(), 3);
    let w = rand(l.cout * g.kdim(), 4);
    let dy = rand(l.n * l.cout * g.p_out(), 5);
    (g, x, w, dy)
}

/// A path that `--ab-direct` or `--ab-broadcast` forbids (A) and forces (B): its name, its thread switch, and
/// whether a conv can take it at all.
struct Path {
    name: &'static str,
    switch: fn(Option<bool>),
    possible: fn(&ConvGeom) -> bool,
    /// The passes it changes: forward and dX, or also dW.
    passes: usize,
}

/// `--ab-direct` / `--ab-broadcast`: each conv's forward and dX (and dW for the broadcast path) with the path
/// forbidden (A) and forced (B), the other special path forbidden in both, one call of each in turn (A B B A ...) so that the host's
/// swings fall on both alike; medians of 12 calls each.
fn ab_path(layers: &[&Layer], path: &Path, other: fn(Option<bool>)) {
    let n = path.name;
    println!(
        "\n| conv | fwd im2col / {n} ms | ratio | dX im2col / {n} ms | ratio | dW im2col / {n} ms | ratio |"
    );
    println!("|---|---|---|---|---|---|---|");
    for l in layers {
        let (g, x, w, dy) = setup(l);
        (path.switch)(Some(true));
        let possible = (path.possible)(&g);
        (path.switch)(None);
        if !possible {
            println!("| {} | — (no {n} path: pointwise) | | | | | |", l.name);
            continue;
        }
        let pass = |on: bool, which: usize| {
            other(Some(false));
            (path.switch)(Some(on));
            let t = Instant::now();
            match which {
                0 => drop(black_box(conv_forward(&x, &w, None, &g))),
                1 => drop(black_box(conv_backward_data(&dy, &w, &g))),
                _ => drop(black_box(conv_backward_weight(&x, &dy, &g))),
            }
            (path.switch)(None);
            other(None);
            t.elapsed().as_secs_f64() * 1e3
        };
        let mut cells = Vec::new();
        for which in 0..path.passes {
            let (mut a, mut b) = (Vec::new(), Vec::new());
            pass(false, which);
            pass(true, which);
            for i in 0..12 {
                let order = if i % 2 == 0 {
                    [false, true]
                } else {
                    [true, false]
                };
                for on in order {
                    let t = pass(on, which);
                    if on { b.push(t) } else { a.push(t) }
                }
            }
            let median = |v: &mut Vec<f64>| {
                v.sort_by(f64::total_cmp);
                v[v.len() / 2]
            };
            let (ma, mb) = (median(&mut a), median(&mut b));
            cells.push(format!("{ma:.2} / {mb:.2} | {:.2}", mb / ma));
        }
        cells.resize(3, "— (same path) | ".to_string());
        println!(
            "| {} | {} | {} | {} |",
            l.name, cells[0], cells[1], cells[2]
        );
    }
}

/// Prints one piece's table and its convs' total GFLOP and seconds (each conv times its count).
fn piece(title: &str, layers: &[&Layer], peak: f64) {
    println!("\n{title}\n");
    println!(
        "| conv | × | m x n x k | GFLOP (fwd) | GEMM alone | fwd GFLOP/s | dX GFLOP/s | dW GFLOP/s |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    let (mut flop, mut secs) = (0.0, 0.0);
    for l in layers {
        let (g, x, w, dy) = setup(l);
        let f = g.flops();
        let fwd = time(|| {
            black_box(conv_forward(&x, &w, None, &g));
        });
        let (dx, dw) = if l.frozen {
            (None, None)
        } else {
            (
                Some(time(|| {
                    black_box(conv_backward_data(&dy, &w, &g));
                })),
                Some(time(|| {
                    black_box(conv_backward_weight(&x, &dy, &g));
                })),
            )
        };
        let rate = |s: Option<f64>| match s {
            Some(s) => format!("{:.0} ({:.0}%)", f / s / 1e9, 100.0 * f / s / 1e9 / peak),
            None => "— (frozen)".to_string(),
        };
        let (m, n, k) = (l.cout, l.n * g.p_out(), g.kdim());
        println!(
            "| {} | {} | {m} x {n} x {k} | {:.2} | {:.0} | {} | {} | {} |",
            l.name,
            l.count,
            f / 1e9,
            gemm_rate(m, n, k),
            rate(Some(fwd)),
            rate(dx),
            rate(dw)
        );
        let passes = if l.frozen { 1.0 } else { 3.0 };
        flop += l.count as f64 * passes * f;
        secs += l.count as f64 * (fwd + dx.unwrap_or(0.0) + dw.unwrap_or(0.0));
    }
    println!(
        "\nAll its convs, forward + backward: {:.1} GFLOP in {:.3} s, {:.0} GFLOP/s.",
        flop / 1e9,
        secs,
        flop / secs / 1e9
    );
}

fn main() {
    let filter: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with("--"))
        .collect();
    let wants = |name: &str| filter.is_empty() || filter.iter().any(|f| name.contains(f.as_str()));
    let kernel = Kernel::detected().map_or("faer (no packed kernel on this CPU)", |k| k.name());
    // a 256-channel 3x3 conv over 90x120 positions as one GEMM
    let peak = gemm_rate(256, 10800, 2304);
    println!(
        "kernel {kernel}, {} threads; packed GEMM at m 256, n 10800, k 2304: {peak:.0} GFLOP/s \
         (the percentages below are of this figure)",
        rayon::current_num_threads()
    );
    // a filter names a piece ("resnet18", "neck") or part of a conv's name ("layer4 3x3")
    let pieces = [
        (
            "resnet18",
            "ResNet-18, 20 images of 120x160 (m = Cout, n = output positions of all images, k = Cin·k²)",
            resnet18(),
        ),
        (
            "neck",
            "IndoorImVoxelNeck 64 → 64, one 40x40x16 volume (m = Cout, n = output voxels, k = Cin·k³)",
            neck64(),
        ),
        (
            "resnet50",
            "ResNet-50's convs, 8 images of 360x480 (m = Cout, n = output positions of all images, k = Cin·k²)",
            resnet50(),
        ),
    ];
    for (key, title, layers) in &pieces {
        // ResNet-50's rows take minutes: only when asked for
        if *key == "resnet50" && filter.is_empty() {
            continue;
        }
        let chosen: Vec<&Layer> = layers
            .iter()
            .filter(|l| wants(key) || filter.iter().any(|f| l.name.contains(f.as_str())))
            .collect();
        if chosen.is_empty() {
            continue;
        }
        let direct = Path {
            name: "direct",
            switch: set_thread_direct_conv,
            possible: runs_direct,
            passes: 2,
        };
        let broadcast = Path {
            name: "broadcast",
            switch: set_thread_broadcast_conv,
            possible: runs_broadcast_weight_gradient,
            passes: 3,
        };
        if std::env::args().any(|a| a == "--ab-direct") {
            ab_path(&chosen, &direct, set_thread_broadcast_conv);
        } else if std::env::args().any(|a| a == "--ab-broadcast") {
            ab_path(&chosen, &broadcast, set_thread_direct_conv);
        } else {
            piece(title, &chosen, peak);
        }
    }
}
