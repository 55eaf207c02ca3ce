//! Synthetic scene generation: ray-casting throughput (criterion "elements" are pixels, so the throughput
//! reads as pixels/s) and the time to generate and write a whole 50-view 320x240 scene.
//!
//! Run: `cargo bench --bench synth`

use std::time::Duration;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use go_n3rdet::data::Layout;
use go_n3rdet::data::synth::{SynthOptions, build_scene, generate, render_view};

/// Large freed buffers are reused instead of being returned to the system (`kernels::alloc`).
#[global_allocator]
static GLOBAL: go_n3rdet::kernels::alloc::RecyclingAllocator =
    go_n3rdet::kernels::alloc::RecyclingAllocator;

fn bench_render(c: &mut Criterion) {
    let opts = SynthOptions {
        scenes: 1,
        views: 50,
        width: 320,
        height: 240,
        ..SynthOptions::default()
    };
    let s = build_scene(&opts, 0);
    let mut g = c.benchmark_group("synth");
    g.sample_size(20).measurement_time(Duration::from_secs(5));
    g.throughput(Throughput::Elements((320 * 240) as u64));
    g.bench_function("render_view_320x240", |b| {
        b.iter(|| render_view(&s.room, &s.cameras[0], 320, 240))
    });
    g.throughput(Throughput::Elements((50 * 320 * 240) as u64));
    g.sample_size(10);
    for layout in [Layout::Scannet, Layout::Arkit] {
        let o = SynthOptions {
            layout,
            ..opts.clone()
        };
        g.bench_function(format!("generate_50_views_320x240_{layout:?}"), |b| {
            b.iter(|| {
                let dir = tempfile::tempdir().unwrap();
                generate(dir.path(), &o, &|_, _| {}).unwrap();
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench_render);
criterion_main!(benches);
