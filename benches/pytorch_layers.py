"""PyTorch's side of `cargo bench --bench layers`: every distinct conv of the ResNet-18 piece (20x3x120x160) and
of the 64-channel neck piece (40x40x16), forward, input gradient (dX) and weight gradient (dW) timed alone, in
GFLOP/s (the forward's 2·m·n·k for each pass, as the Rust bench counts). Prints the same rows as the Rust table,
so that the two can be read side by side; run both in the same sitting (not at the same time).

Not run by CI. Needs PyTorch in a virtualenv outside the repository (see benches/pytorch_baseline.py).

    python3 benches/pytorch_layers.py                 # both pieces
    python3 benches/pytorch_layers.py "layer4 3x3"    # the convs whose name contains it
"""
import statistics
import sys
import time

import torch

# (name, count, n, cin, cout, input size (d, h, w; d = 1 for 2D), kernel, stride, frozen): as benches/layers.rs
RESNET18 = [
    ("conv1 (stem) 7x7/2", 1, 20, 3, 64, (1, 120, 160), 7, 2, True),
    ("layer1 3x3", 4, 20, 64, 64, (1, 30, 40), 3, 1, True),
    ("layer2.0.conv1 3x3/2", 1, 20, 64, 128, (1, 30, 40), 3, 2, False),
    ("layer2 3x3", 3, 20, 128, 128, (1, 15, 20), 3, 1, False),
    ("layer2 downsample 1x1/2", 1, 20, 64, 128, (1, 30, 40), 1, 2, False),
    ("layer3.0.conv1 3x3/2", 1, 20, 128, 256, (1, 15, 20), 3, 2, False),
    ("layer3 3x3", 3, 20, 256, 256, (1, 8, 10), 3, 1, False),
    ("layer3 downsample 1x1/2", 1, 20, 128, 256, (1, 15, 20), 1, 2, False),
    ("layer4.0.conv1 3x3/2", 1, 20, 256, 512, (1, 8, 10), 3, 2, False),
    ("layer4 3x3", 3, 20, 512, 512, (1, 4, 5), 3, 1, False),
    ("layer4 downsample 1x1/2", 1, 20, 256, 512, (1, 8, 10), 1, 2, False),
]
NECK64 = [
    ("64→64 3³ (down0, up0, out0)", 4, 1, 64, 64, (40, 40, 16), 3, 1, False),
    ("down1.conv0 64→128 3³/2", 1, 1, 64, 128, (40, 40, 16), 3, 2, False),
    ("down1 downsample 64→128 1³/2", 1, 1, 64, 128, (40, 40, 16), 1, 2, False),
    ("128→128 3³ (down1, up1)", 2, 1, 128, 128, (20, 20, 8), 3, 1, False),
    ("out1 128→64 3³", 1, 1, 128, 64, (20, 20, 8), 3, 1, False),
    ("down2.conv0 128→256 3³/2", 1, 1, 128, 256, (20, 20, 8), 3, 2, False),
    ("down2 downsample 128→256 1³/2", 1, 1, 128, 256, (20, 20, 8), 1, 2, False),
    ("down2.conv1 256→256 3³", 1, 1, 256, 256, (10, 10, 4), 3, 1, False),
    ("out2 256→64 3³", 1, 1, 256, 64, (10, 10, 4), 3, 1, False),
]


def median_seconds(fn):
    """Median of at least 3 calls and 0.5 s after one warm-up call, as benches/layers.rs."""
    fn()
    ts, start = [], time.perf_counter()
    while len(ts) < 3 or time.perf_counter() - start < 0.5:
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def piece(title, layers):
    print(f"\n{title}\n")
    print("| conv | × | m x n x k | GFLOP (fwd) | fwd GFLOP/s | dX GFLOP/s | dW GFLOP/s |")
    print("|---|---|---|---|---|---|---|")
    flop = secs = 0.0
    for name, count, n, cin, cout, ins, k, s, frozen in layers:
        three_d = ins[0] > 1
        shape = (n, cin) + (ins if three_d else ins[1:])
        ks = (k,) * (3 if three_d else 2)
        x = torch.rand(shape) * 2 - 1
        w = torch.rand((cout, cin) + ks) * 2 - 1
        conv = torch.nn.functional.conv3d if three_d else torch.nn.functional.conv2d
        with torch.no_grad():
            y = conv(x, w, None, s, k // 2)
        dy = torch.rand(y.shape) * 2 - 1
        dims = len(ks)
        args = (dy, x, w, None, (s,) * dims, (k // 2,) * dims, (1,) * dims, False, (0,) * dims, 1)
        back = torch.ops.aten.convolution_backward
        f = 2.0 * cout * y[0, 0].numel() * n * cin * k ** dims
        with torch.no_grad():
            fwd = median_seconds(lambda: conv(x, w, None, s, k // 2))
            dx = None if frozen else median_seconds(lambda: back(*args, [True, False, False]))
            dw = None if frozen else median_seconds(lambda: back(*args, [False, True, False]))

        def rate(t):
            return "— (frozen)" if t is None else f"{f / t / 1e9:.0f}"

        m, cols, kd = cout, n * y[0, 0].numel(), cin * k ** dims
        print(f"| {name} | {count} | {m} x {cols} x {kd} | {f / 1e9:.2f} | {rate(fwd)} | {rate(dx)} | {rate(dw)} |")
        flop += count * (1 if frozen else 3) * f
        secs += count * (fwd + (dx or 0.0) + (dw or 0.0))
    print(f"\nAll its convs, forward + backward: {flop / 1e9:.1f} GFLOP in {secs:.3f} s, {flop / secs / 1e9:.0f} GFLOP/s.")


def main():
    filt = [a for a in sys.argv[1:] if not a.startswith("--")]
    torch.set_num_threads(2)
    print(f"PyTorch {torch.__version__}, {torch.get_num_threads()} threads")
    for key, title, layers in (
        ("resnet18", "ResNet-18, 20 images of 120x160", RESNET18),
        ("neck", "IndoorImVoxelNeck 64 → 64, one 40x40x16 volume", NECK64),
    ):
        chosen = [l for l in layers if not filt or any(f in key or f in l[0] for f in filt)]
        if chosen:
            piece(title, chosen)


if __name__ == "__main__":
    main()
