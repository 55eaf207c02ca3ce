"""One whole training step, ours against the PyTorch port, on the same inputs, alternated in one sitting.

A step is forward + backward + gradient clipping + AdamW, in f32, of `small` and of the reduced
`go-n3rdet-r50` (configs/r50-reduced.toml). Both sides run the pass that `go-n3rdet trace --config C --seed 0`
records: ours is the criterion bench `train_step_<name>` of benches/detector.rs (criterion's median), the
port reads that trace's inputs and parameters and times the same step (the median of at least 5 steps and 10 s,
after one warm-up step). Not run by CI.

    python bench_step.py --bin ../../target/release/go-n3rdet              # the port alone
    python bench_step.py --bin ../../target/release/go-n3rdet --compare    # ours and the port, alternated
    python bench_step.py --bin ... --compare --only small --rounds 3 --profile

`--profile` prints where the port's time goes (torch.profiler, the ops by self CPU time) after the timing;
our side's per-op table is `GO_N3RDET_OP_PROFILE=1 cargo bench --bench detector -- train_step_<name>`.
"""

import argparse
import os
import subprocess
import sys
import tempfile
import time

import torch

from go_n3rdet_torch import Port, read_trace

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.join(HERE, "..", "..")
sys.path.insert(0, os.path.join(ROOT, "benches"))
from pytorch_baseline import alternate, print_rows  # noqa: E402

CONFIGS = {"small": "small", "r50_reduced": os.path.join(HERE, "configs", "r50-reduced.toml")}


def port_step(trace_path):
    """The port's training step on a trace: the model, AdamW with the config's rates (the backbone at
    `backbone_lr_mult`), clipping at `grad_clip`."""
    port = Port(read_trace(trace_path), torch.float32)
    tc = port.cfg["train"]
    named = port.trainable_params()
    groups = [
        {"params": [t for n, t in named if "backbone" in n], "lr": tc["lr"] * tc["backbone_lr_mult"]},
        {"params": [t for n, t in named if "backbone" not in n], "lr": tc["lr"]},
    ]
    opt = torch.optim.AdamW(
        [g for g in groups if g["params"]], lr=tc["lr"], betas=(0.9, 0.999), eps=1e-8, weight_decay=tc["weight_decay"]
    )
    params = [t for _, t in named]

    def step(phases=None):
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        _, _, total = port.forward()
        t1 = time.perf_counter()
        total.backward()
        t2 = time.perf_counter()
        torch.nn.utils.clip_grad_norm_(params, tc["grad_clip"])
        opt.step()
        if phases is not None:
            for k, v in (("forward", t1 - t0), ("backward", t2 - t1), ("clip + AdamW", time.perf_counter() - t2)):
                phases[k] = phases.get(k, 0.0) + v

    return step


def profile(name, step, steps=3):
    """Where the port's step goes: forward (by stage, from the port's `fwd.*` profiler labels), backward and
    the optimiser, in seconds per step."""
    phases = {}
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        for _ in range(steps):
            step(phases)
    stages = {e.key: e.cpu_time_total / 1e6 / steps for e in prof.key_averages() if e.key.startswith("fwd.")}
    print(f"\n{name}: the port's step, seconds per step over {steps} profiled steps (the profiler adds its cost)")
    print(f"  forward {phases['forward'] / steps:.3f}")
    for k, v in sorted(stages.items(), key=lambda kv: -kv[1]):
        print(f"    {k[4:]:<22} {v:.3f}")
    print(f"  backward {phases['backward'] / steps:.3f}")
    print(f"  clip + AdamW {phases['clip + AdamW'] / steps:.3f}")
    print("  ops by self CPU time:")
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=12))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bin", required=True, help="the go-n3rdet binary (writes the traces)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--compare", action="store_true", help="also run our criterion bench and print the ratios")
    ap.add_argument("--rounds", type=int, default=2, help="alternated ours / port rounds per config")
    ap.add_argument("--only", action="append", default=[], help="configs whose name contains this")
    ap.add_argument("--profile", action="store_true", help="print the port's time per op")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    names = [n for n in CONFIGS if not a.only or any(s in n for s in a.only)]
    if a.compare:
        print("building the detector bench ...", file=sys.stderr)
        subprocess.run(
            ["cargo", "bench", "--bench", "detector", "--no-run"], cwd=ROOT, check=True, stderr=subprocess.DEVNULL
        )
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for name in names:
            path = os.path.join(d, f"{name}.safetensors")
            subprocess.run(
                [a.bin, "trace", "--config", CONFIGS[name], "--seed", "0", "--dtype", "f32", "--out", path],
                check=True,
                capture_output=True,
            )
            step = port_step(path)
            rounds = a.rounds if a.compare else 1
            o, t = alternate(f"train_step_{name}", name, step, rounds, a.compare, "PyTorch port")
            if a.profile:
                profile(name, step)
            rows.append((name, o, t))
            del step
    print(
        f"\nwhole training step (forward + backward + clip + AdamW, f32), median seconds, {a.threads} threads, "
        f"torch {torch.__version__}\n"
    )
    print_rows(rows, "config", "PyTorch port", a.compare)


if __name__ == "__main__":
    main()
