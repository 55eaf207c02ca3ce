"""PyTorch timings of the pieces benchmarked in benches/detector.rs, and the ours / PyTorch table.

Not run by CI. Needs PyTorch and torchvision in a virtualenv outside the repository
(`python3 -m venv ~/torchenv && ~/torchenv/bin/pip install torch torchvision safetensors`; the
neck is the one in fixtures/torch_golden/make_fixtures.py).

    python3 benches/pytorch_baseline.py                  # PyTorch only
    python3 benches/pytorch_baseline.py --compare        # ours (criterion) and PyTorch, alternated, and the ratios
    python3 benches/pytorch_baseline.py --compare --only resnet18 --rounds 3

`--compare` runs `cargo bench --bench detector -- <piece>` for our figure (criterion's median, read from
`target/criterion/detector/<piece>/new/estimates.json`) and then the same piece in PyTorch, round after round, so
that both are measured in the same sitting. Each piece is forward + backward with the loss being the sum of the
outputs' means: ResNets with the stem and layer1 frozen and BN in eval mode (the presets' `frozen_stages = 1`,
`norm_eval`), the 3D neck with train-mode BN.
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import time

import torch
import torchvision

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, os.path.join(ROOT, "fixtures", "torch_golden"))
from make_fixtures import Neck3d  # noqa: E402


def timeit(fn, min_reps=5, min_seconds=10.0):
    """Median and best seconds of `fn` after one warm-up call: at least `min_reps` calls and `min_seconds`."""
    fn()
    ts = []
    start = time.perf_counter()
    while len(ts) < min_reps or time.perf_counter() - start < min_seconds:
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts), min(ts)


def resnet_step(depth, shape):
    net = {18: torchvision.models.resnet18, 50: torchvision.models.resnet50}[depth]()
    net.eval()  # norm_eval: BN uses its running statistics
    for n, p in net.named_parameters():
        frozen = n.startswith(("conv1", "bn1", "layer1")) or ".bn" in n or "downsample.1" in n
        p.requires_grad_(not frozen)
    x = torch.randn(*shape)

    def step():
        y = net.maxpool(net.relu(net.bn1(net.conv1(x))))
        outs = []
        for layer in (net.layer1, net.layer2, net.layer3, net.layer4):
            y = layer(y)
            outs.append(y)
        sum(o.mean() for o in outs).backward()
        net.zero_grad(set_to_none=True)

    return step


def neck_step(cin, cout):
    neck = Neck3d(cin, cout)
    neck.train()
    v = torch.randn(1, cin, 40, 40, 16, requires_grad=True)

    def step():
        sum(o.mean() for o in neck(v)).backward()
        neck.zero_grad(set_to_none=True)
        v.grad = None

    return step


# (criterion name in benches/detector.rs, description, PyTorch step factory)
PIECES = [
    ("resnet18_fwd_bwd_20x3x120x160", "ResNet-18 20x3x120x160", lambda: resnet_step(18, (20, 3, 120, 160))),
    ("neck3d_64ch_fwd_bwd_40x40x16", "neck 64 -> 64, 40x40x16", lambda: neck_step(64, 64)),
    ("resnet50_fwd_bwd_8x3x360x480", "ResNet-50 8x3x360x480", lambda: resnet_step(50, (8, 3, 360, 480))),
    ("neck3d_256to128_fwd_bwd_40x40x16", "neck 256 -> 128, 40x40x16", lambda: neck_step(256, 128)),
]


def target_dir():
    return os.environ.get("CARGO_TARGET_DIR", os.path.join(ROOT, "target"))


def ours(name):
    """Runs the criterion bench `name` and returns its median seconds per iteration."""
    subprocess.run(["cargo", "bench", "--bench", "detector", "--", name], cwd=ROOT, check=True,
                   stdout=subprocess.DEVNULL)
    path = os.path.join(target_dir(), "criterion", "detector", name, "new", "estimates.json")
    with open(path) as f:
        return json.load(f)["median"]["point_estimate"] / 1e9


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--compare", action="store_true", help="also run our criterion benches and print ratios")
    ap.add_argument("--rounds", type=int, default=2, help="alternated ours/PyTorch rounds per piece")
    ap.add_argument("--only", action="append", default=[], help="pieces whose name contains this (repeatable)")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    pieces = [p for p in PIECES if not a.only or any(s in p[0] for s in a.only)]
    if not pieces:
        sys.exit(f"no piece matches {a.only}; pieces: {', '.join(p[0] for p in PIECES)}")
    if a.compare:
        print("building the detector bench ...", file=sys.stderr)
        subprocess.run(["cargo", "bench", "--bench", "detector", "--no-run"], cwd=ROOT, check=True,
                       stderr=subprocess.DEVNULL)
    rows = []
    for name, desc, factory in pieces:
        step = factory()
        rows.append((desc, *alternate(name, desc, step, a.rounds if a.compare else 1, a.compare)))
        del step
    print(f"\nforward + backward, median seconds per step, {a.threads} threads, torch {torch.__version__}\n")
    print_rows(rows, "piece", "PyTorch", a.compare)


def alternate(bench, desc, step, rounds, compare, label="PyTorch"):
    """`rounds` rounds of our criterion bench `bench` (when `compare`) then the PyTorch `step`, alternated:
    (our medians, PyTorch medians), in seconds."""
    o, t = [], []
    for r in range(rounds):
        if compare:
            o.append(ours(bench))
            print(f"  {desc}: ours {o[-1]:.3f} s (round {r + 1})", file=sys.stderr)
        t.append(timeit(step)[0])
        print(f"  {desc}: {label} {t[-1]:.3f} s (round {r + 1})", file=sys.stderr)
    return o, t


def print_rows(rows, what, label, compare):
    """The markdown table of (description, ours, PyTorch) rows with the ratio of the medians, or PyTorch's
    figures alone."""
    if compare:
        print(f"| {what} | ours (s) | {label} (s) | ours / PyTorch |")
        print("|---|---|---|---|")
        for desc, o, t in rows:
            fmt = lambda xs: ", ".join(f"{x:.3f}" for x in xs)  # noqa: E731
            print(f"| {desc} | {fmt(o)} | {fmt(t)} | {statistics.median(o) / statistics.median(t):.2f} |")
    else:
        for desc, _, t in rows:
            print(f"{desc}: {t[0]:.3f} s")


if __name__ == "__main__":
    main()
