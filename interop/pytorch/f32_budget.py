"""The f32 error budget: our f32 pass against the PyTorch port in f64, per tensor group.

For each config: `go-n3rdet trace --dtype f64` and the port's rerun of it give the reference (equal to our f64
pass at rtol 1e-9, check_all.py); `go-n3rdet trace --dtype f32` is the same pass in f32 (the same room, views,
draws and parameters, rounded to f32). Per tensor the error is normwise, max |a − b| / max |b|; per group the
table shows the largest over its tensors and which tensor it is. A porting user can hold an f32 backend to
these figures (README.md here, "The f32 error budget").

    python f32_budget.py --bin ../../target/release/go-n3rdet [--configs tiny,small,configs/r50-reduced.toml]
"""

import argparse
import os
import subprocess
import tempfile

import torch
from safetensors import safe_open

from go_n3rdet_torch import run_trace

GROUPS = [
    "act.backbone",
    "act.neck.p2",
    "act.volume",
    "act.nerf.voxel_opacity",
    "act.nerf.ray",
    "act.nerf.sample_depths",
    "act.neck_3d",
    "act.bbox_head",
    "loss.",
    "grad.backbone",
    "grad.neck.",
    "grad.volume",
    "grad.neck_3d",
    "grad.bbox_head",
    "grad.mapping",
    "grad.nerf_mlp",
]


def load(path):
    with safe_open(path, framework="pt") as f:
        return {k: f.get_tensor(k).to(torch.float64) for k in f.keys()}


def budget(binary, config, d):
    tag = os.path.basename(config).replace(".toml", "")
    p64, p32, ref = (os.path.join(d, f"{tag}.{s}.safetensors") for s in ("f64", "f32", "torch"))
    for dt, p in (("f64", p64), ("f32", p32)):
        subprocess.run(
            [binary, "trace", "--config", config, "--dtype", dt, "--out", p], check=True, capture_output=True
        )
    run_trace(p64, ref)
    a, b = load(p32), load(ref)
    rows = {}
    for n, y in b.items():
        g = next((g for g in GROUPS if n.startswith(g)), None)
        if g is None or n not in a:
            continue
        scale = y.abs().max().item()
        if scale == 0:
            continue
        e = (a[n] - y).abs().max().item() / scale
        if e >= rows.get(g, (-1.0, ""))[0]:
            rows[g] = (e, n)
    return tag, rows


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bin", required=True)
    ap.add_argument("--configs", default="tiny,small")
    a = ap.parse_args()
    results = []
    with tempfile.TemporaryDirectory() as d:
        for c in a.configs.split(","):
            results.append(budget(a.bin, c, d))
    print("| group | " + " | ".join(t for t, _ in results) + " | worst tensor (last config) |")
    print("|---|" + "---|" * len(results) + "---|")
    for g in GROUPS:
        cells = [f"{r[g][0]:.1e}" if g in r else "-" for _, r in results]
        worst = results[-1][1].get(g, (0, "-"))[1]
        print(f"| `{g}` | " + " | ".join(cells) + f" | `{worst}` |")


if __name__ == "__main__":
    main()
