//! Peak resident memory of one conv3d forward + backward at the neck's largest shape (256 -> 256, 3x3x3,
//! 40x40x16). Prints the figure and exits non-zero above the 1.5 GB bound.
//!
//! Run: `cargo bench --bench conv3d_memory`

use go_n3rdet::sysinfo::peak_rss_bytes;
use go_n3rdet::{SeededRng, Tensor};

/// Large freed buffers are reused instead of being returned to the system (`kernels::alloc`).
#[global_allocator]
static GLOBAL: go_n3rdet::kernels::alloc::RecyclingAllocator =
    go_n3rdet::kernels::alloc::RecyclingAllocator;

fn main() {
    let mut r = SeededRng::new(1);
    let before = peak_rss_bytes().unwrap_or(0);
    let x = Tensor::<f32>::rand_uniform(&[1, 256, 40, 40, 16], -1.0, 1.0, &mut r).with_grad();
    let w = Tensor::<f32>::rand_uniform(&[256, 256, 3, 3, 3], -0.01, 0.01, &mut r).with_grad();
    let t = std::time::Instant::now();
    let y = x.conv3d(&w, None, [1, 1, 1], [1, 1, 1]);
    let fwd = t.elapsed().as_secs_f64();
    y.mul(&y).sum_all().backward();
    let total = t.elapsed().as_secs_f64();
    let peak = peak_rss_bytes().unwrap_or(0);
    let gb = peak as f64 / 1e9;
    println!(
        "conv3d 256->256 3x3x3 @ 40x40x16 f32: forward {fwd:.2} s, forward+backward {total:.2} s, peak RSS {gb:.3} GB (before {:.3} GB)",
        before as f64 / 1e9
    );
    assert!(x.grad().is_some() && w.grad().is_some());
    if gb >= 1.5 {
        eprintln!("peak resident memory {gb:.3} GB exceeds the 1.5 GB bound");
        std::process::exit(1);
    }
}
