#!/usr/bin/env python3
"""Data-parallel scaling on this machine, and the communication model it checks (docs/scaling.md).

Measures one training step of a preset at a global batch of 2 scenes: one process with 2 threads against 2 MPI
ranks with 1 thread each, alternated A B A B in one sitting. Reads per-step seconds from each run's log.jsonl,
and rank 0's bytes and seconds in exchanges (exchange_bytes, exchange_seconds), and compares the bytes with
the model's (docs/scaling.md, "Communication model"). Nothing else may run on the machine meanwhile.

    cargo build --release --features mpi
    python3 benches/mpi_scaling.py [--config small] [--steps 12] [--rounds 2] [--bin target/release/go-n3rdet]
    python3 benches/mpi_scaling.py --project     # the projection table of docs/scaling.md from its inputs

Only the Python standard library is used.
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile

MPIRUN = ["mpirun", "--allow-run-as-root", "--oversubscribe", "--mca", "btl_vader_single_copy_mechanism", "none"]


def trainable_parameters(binary, config):
    err = subprocess.run([binary, "config", config], capture_output=True, text=True, check=True).stderr
    # "<name>: <all> parameters, <trainable> of them trainable"
    return int(err.strip().split(",")[1].split()[0])


def gradient_bytes_sent(length, n, b, rank, width):
    """The model of src/train/batch.rs (gradient_bytes_sent), written again here."""
    def seg(j):
        q, r = divmod(length, n)
        return q + (1 if j < r else 0)
    others = sum(seg(j) for j in range(n) if j != rank)
    return (b * others + (n - 1) * seg(rank)) * width


# Inputs of the projection (docs/scaling.md, "Projection"): trainable parameters (`go-n3rdet config NAME`) and
# the seconds of one scene's training step on a node like this machine (2 threads).
# small: this script's 1 x 2 threads step of 2 scenes, halved (2026-12-25); r50: `paper_scale -- train --config
# go-n3rdet-r50` (2026-12-25); r101: `paper_scale -- train` (docs/benchmarks.md).
PRESETS = {
    "small": (4_192_944, 0.79),
    "go-n3rdet-r50": (102_934_912, 91.0),
    "go-n3rdet-r101": (121_874_816, 132.0),
}
# (name, bandwidth in bytes/s reached by MPI, latency per message in s)
NETWORKS = [("10 GbE", 0.8 * 10e9 / 8, 30e-6), ("25 GbE", 0.8 * 25e9 / 8, 15e-6)]


def exchange_seconds(p, n, b, bandwidth, latency, width=4):
    """The model: an all-to-all and an all-gather, each N - 1 messages per rank; rank 0's bytes."""
    return 2 * (n - 1) * latency + gradient_bytes_sent(p, n, b, 0, width) / bandwidth


def project(speedup):
    print(f"node = this machine's 2 cores x {speedup:g} in compute speed\n")
    print("| preset | P (trainable) | step of 1 scene | network | " + " | ".join(f"{n} nodes" for n in (8, 32, 128)) + " |")
    print("|---|---|---|---|" + "---|" * 3)
    for name, (p, step) in PRESETS.items():
        step /= speedup
        for net, bw, lat in NETWORKS:
            cells = []
            for n in (8, 32, 128):
                t = exchange_seconds(p, n, 1, bw, lat)
                cells.append(f"{step + t:.3g} s, {step / (step + t):.1%}")
            print(f"| {name} | {p / 1e6:.1f} M | {step:.3g} s | {net} | " + " | ".join(cells) + " |")


def run(cmd, out):
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    with open(os.path.join(out, "log.jsonl")) as f:
        lines = [json.loads(l) for l in f]
    return lines[1:]  # the first step warms caches and the allocator


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--bin", default="target/release/go-n3rdet")
    ap.add_argument("--config", default="small")
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--project", action="store_true", help="print the projection table and stop")
    ap.add_argument("--node-speedup", type=float, default=1.0, help="projection: a node computes this much faster")
    a = ap.parse_args()
    if a.project:
        project(a.node_speedup)
        return
    info = subprocess.run([a.bin, "info"], capture_output=True, text=True, check=True).stdout
    if "built with the mpi feature" not in info:
        sys.exit(f"{a.bin} was built without the mpi feature: cargo build --release --features mpi")
    tmp = tempfile.mkdtemp(prefix="mpi-scaling-")
    data = os.path.join(tmp, "data")
    subprocess.run([a.bin, "synth", "--out", data, "--scenes", "6", "--views", "40", "--split", "train"],
                   check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    train = ["train", "--config", a.config, "--data", data, "--steps", str(a.steps), "--batch-size", "2", "--no-val"]
    one, two, sent, inside = [], [], [], []
    for k in range(a.rounds):
        out = os.path.join(tmp, f"one{k}")
        one += [l["seconds"] for l in run([a.bin, "--threads", "2"] + train + ["--out", out], out)]
        out = os.path.join(tmp, f"two{k}")
        lines = run(MPIRUN + ["-np", "2", a.bin, "--threads", "1"] + train + ["--out", out], out)
        two += [l["seconds"] for l in lines]
        sent += [l["exchange_bytes"] for l in lines]
        inside += [l["exchange_seconds"] for l in lines]
    p = trainable_parameters(a.bin, a.config)
    model = gradient_bytes_sent(p, 2, 1, 0, 4)
    m1, m2 = statistics.median(one), statistics.median(two)
    print(f"{a.config}: {p} trainable parameters, global batch 2, {a.rounds} rounds x {a.steps - 1} steps")
    print(f"1 process x 2 threads : {m1:.3f} s/step (median)")
    print(f"2 ranks x 1 thread    : {m2:.3f} s/step (median), ratio {m2 / m1:.3f}")
    print(f"rank 0 sent           : {statistics.median(sent) / 1e6:.2f} MB/step; model (gradients) {model / 1e6:.2f} MB")
    print(f"rank 0 in exchanges   : {statistics.median(inside) * 1e3:.1f} ms/step (waiting for rank 1 included), "
          f"{statistics.median(sent) / statistics.median(inside) / 1e9:.2f} GB/s effective")


if __name__ == "__main__":
    main()
