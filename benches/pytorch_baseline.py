"""PyTorch timings of the pieces benchmarked in benches/detector.rs, on the same machine, for ratios in the notes.
Not run by CI. Needs `pip install torch torchvision`.

    python3 benches/pytorch_baseline.py [--threads 2]
"""
import argparse
import os
import sys
import time

import torch
import torchvision

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "fixtures", "torch_golden"))
from make_fixtures import Neck3d  # noqa: E402


def timeit(fn, reps=5):
    fn()
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return min(ts), sorted(ts)[len(ts) // 2]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    r18 = torchvision.models.resnet18()
    r18.eval()
    for n, p in r18.named_parameters():
        p.requires_grad_(not (n.startswith("conv1") or n.startswith("bn1") or n.startswith("layer1") or "bn" in n or "downsample.1" in n))
    x = torch.randn(20, 3, 120, 160)

    def r18_step():
        y = r18.maxpool(r18.relu(r18.bn1(r18.conv1(x))))
        outs = []
        for l in (r18.layer1, r18.layer2, r18.layer3, r18.layer4):
            y = l(y)
            outs.append(y)
        sum(o.mean() for o in outs).backward()

    neck = Neck3d(64, 64)
    neck.train()
    v = torch.randn(1, 64, 40, 40, 16, requires_grad=True)

    def neck_step():
        sum(o.mean() for o in neck(v)).backward()

    for name, fn in (("resnet18 fwd+bwd 20x3x120x160 (frozen stem+layer1, frozen BN)", r18_step), ("neck3d 64ch fwd+bwd 40x40x16", neck_step)):
        best, med = timeit(fn)
        print(f"{name}: best {best:.3f} s, median {med:.3f} s ({a.threads} threads)")


if __name__ == "__main__":
    main()
