//! Kernel throughput at the model's shapes. FLOP counts are given as criterion "elements", so the reported
//! throughput reads directly as FLOP/s. Compare each conv with the GEMM of the same m x n x k.
//!
//! Run: `cargo bench --bench kernels` (or `-- gemm`, `-- conv2d`, `-- conv3d`, `-- bilinear` for one group).

use std::hint::black_box;
use std::time::Duration;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use go_n3rdet::kernels::gemm::{gemm, gemm_par};
use go_n3rdet::{SeededRng, Tensor};

/// Large freed buffers are reused instead of being returned to the system (`kernels::alloc`).
#[global_allocator]
static GLOBAL: go_n3rdet::kernels::alloc::RecyclingAllocator =
    go_n3rdet::kernels::alloc::RecyclingAllocator;

fn rand(shape: &[usize], seed: u64) -> Tensor<f32> {
    Tensor::rand_uniform(shape, -1.0, 1.0, &mut SeededRng::new(seed))
}

/// GEMM shapes (m, n, k) equivalent to the convolutions below, plus the NeRF MLP's linear layer.
const GEMM_SHAPES: &[(&str, usize, usize, usize)] = &[
    ("conv2d_256_3x3_90x120", 256, 10800, 2304),
    ("conv3d_256_3x3x3_40x40x16", 256, 25600, 6912),
    ("conv3d_64_3x3x3_40x40x16", 64, 25600, 1728),
    ("nerf_linear_262144x256x133", 262144, 256, 133),
];

fn bench_gemm(c: &mut Criterion) {
    let mut g = c.benchmark_group("gemm");
    g.sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(5));
    for &(name, m, n, k) in GEMM_SHAPES {
        let a = rand(&[m, k], 1);
        let b = rand(&[k, n], 2);
        let mut out = vec![0.0f32; m * n];
        g.throughput(Throughput::Elements((2 * m * n * k) as u64));
        g.bench_function(name, |bch| {
            bch.iter(|| {
                gemm(
                    m,
                    n,
                    k,
                    a.data(),
                    false,
                    b.data(),
                    false,
                    &mut out,
                    false,
                    1.0,
                    gemm_par(),
                )
            })
        });
    }
    g.finish();
}

fn bench_conv2d(c: &mut Criterion) {
    let mut g = c.benchmark_group("conv2d");
    g.sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(10));
    // ResNet-50 layer1/FPN shape: 256 -> 256, 3x3, stride 1, pad 1, at 90x120, batch 8
    let (n, ci, co, h, w) = (8, 256, 256, 90, 120);
    let x = rand(&[n, ci, h, w], 3);
    let wt = rand(&[co, ci, 3, 3], 4).mul_scalar(0.02);
    let flops = (2 * n * co * h * w * ci * 9) as u64;
    g.throughput(Throughput::Elements(flops));
    g.bench_function("fwd_256_3x3_90x120_b8", |b| {
        b.iter(|| black_box(x.conv2d(&wt, None, [1, 1], [1, 1])))
    });
    let xg = x.with_grad();
    let wg = wt.with_grad();
    // backward = input gradient + weight gradient = 2x forward FLOPs
    g.throughput(Throughput::Elements(2 * flops));
    g.bench_function("bwd_256_3x3_90x120_b8", |b| {
        b.iter_with_setup(
            || xg.conv2d(&wg, None, [1, 1], [1, 1]).sum_all(),
            |loss| {
                loss.backward();
                xg.zero_grad();
                wg.zero_grad();
            },
        )
    });
    // 1x1 bottleneck conv at the same size: 256 -> 64
    let w1 = rand(&[64, ci, 1, 1], 5);
    g.throughput(Throughput::Elements((2 * n * 64 * h * w * ci) as u64));
    g.bench_function("fwd_256to64_1x1_90x120_b8", |b| {
        b.iter(|| black_box(x.conv2d(&w1, None, [1, 1], [0, 0])))
    });
    g.finish();
}

fn bench_conv3d(c: &mut Criterion) {
    let mut g = c.benchmark_group("conv3d");
    g.sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(10));
    for ch in [64usize, 256] {
        let x = rand(&[1, ch, 40, 40, 16], 6);
        let wt = rand(&[ch, ch, 3, 3, 3], 7).mul_scalar(0.01);
        let flops = (2 * ch * 25600 * ch * 27) as u64;
        g.throughput(Throughput::Elements(flops));
        g.bench_function(format!("fwd_{ch}_3x3x3_40x40x16"), |b| {
            b.iter(|| black_box(x.conv3d(&wt, None, [1, 1, 1], [1, 1, 1])))
        });
        let xg = x.with_grad();
        let wg = wt.with_grad();
        g.throughput(Throughput::Elements(2 * flops));
        g.bench_function(format!("bwd_{ch}_3x3x3_40x40x16"), |b| {
            b.iter_with_setup(
                || xg.conv3d(&wg, None, [1, 1, 1], [1, 1, 1]).sum_all(),
                |loss| {
                    loss.backward();
                    xg.zero_grad();
                    wg.zero_grad();
                },
            )
        });
    }
    g.finish();
}

fn bench_bilinear(c: &mut Criterion) {
    let mut g = c.benchmark_group("bilinear");
    g.sample_size(20).measurement_time(Duration::from_secs(5));
    // 512 rays x 64 samples projected into 20 source maps of 35 channels at 30x40
    let (v, ch, h, w, p) = (20, 35, 30, 40, 512 * 64);
    let maps = rand(&[v, ch, h, w], 8);
    let mut r = SeededRng::new(9);
    let pts: Vec<f32> = (0..v * p * 2).map(|i| if i % 2 == 0 { r.uniform_range(-2.0, 42.0) } else { r.uniform_range(-2.0, 32.0) } as f32).collect();
    let pts = Tensor::from_vec(pts, &[v, p, 2]);
    g.throughput(Throughput::Elements((v * p) as u64));
    g.bench_function("fwd_20x35x30x40_32768pts", |b| {
        b.iter(|| black_box(maps.bilinear_sample(&pts)))
    });
    let mg = maps.with_grad();
    let pg = pts.with_grad();
    g.bench_function("fwd_bwd_20x35x30x40_32768pts", |b| {
        b.iter(|| {
            mg.bilinear_sample(&pg).sum_all().backward();
            mg.zero_grad();
            pg.zero_grad();
        })
    });
    g.finish();
}

criterion_group!(
    benches,
    bench_gemm,
    bench_conv2d,
    bench_conv3d,
    bench_bilinear
);
criterion_main!(benches);
