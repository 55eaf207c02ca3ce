"""Checks the port against go-n3rdet over configs and ablation rows, in f64, the way a user would:

    go-n3rdet trace --config C [--row R] --dtype f64 --out ours.safetensors
    python run_trace.py ours.safetensors torch.safetensors
    go-n3rdet compare torch.safetensors ours.safetensors --rtol 1e-9 --atol ATOL

for every case, and prints one line per case and a summary (README.md here, "Checking").

    python check_all.py --bin ../../target/release/go-n3rdet --out /tmp/port-check \
        [--configs tiny,small,configs/r50-reduced.toml] [--rows all|none|naive,full,...] [--checkpoint CK]

Exits 1 when any case fails.
"""

import argparse
import json
import os
import re
import subprocess
import sys
import time

from go_n3rdet_torch import run_trace

RTOL = 1e-9
# The absolute tolerance per tensor group, for the elements near zero
# (docs/trace-format.md, "Checking another backend"): activations and losses at 1e-12; gradients at 1e-10,
# about 1e-9 of a gradient tensor's largest entries (0.01 .. 1), because the rendered depth of a nearly empty
# ray has a gradient that grows as 1 / Σ w and so amplifies f64 rounding into every gradient behind it.
ATOL = {"act.": 1e-12, "loss.": 1e-12, "grad.": 1e-10}


def rows_of(binary: str) -> list:
    """Every row `go-n3rdet ablate --rows` accepts, read from its help."""
    out = subprocess.run([binary, "ablate", "--help"], capture_output=True, text=True, check=True).stdout
    text = " ".join(out.split())
    m = re.search(r"Rows: (.*?); the NeRF couplings: (.*?) \[default", text)
    names = (m.group(1) + ", " + m.group(2)).replace("(control)", "")
    return [n.strip() for n in names.split(",") if n.strip()]


def check(binary, out_dir, config, row, checkpoint):
    tag = os.path.basename(config).replace(".toml", "") + (f"+{row}" if row else "") + ("+ckpt" if checkpoint else "")
    ours = os.path.join(out_dir, f"{tag}.ours.safetensors")
    theirs = os.path.join(out_dir, f"{tag}.torch.safetensors")
    cmd = [binary, "trace", "--config", config, "--dtype", "f64", "--out", ours]
    if row:
        cmd += ["--row", row]
    if checkpoint:
        cmd += ["--checkpoint", checkpoint]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True)
    t1 = time.perf_counter()
    run_trace(ours, theirs)
    t2 = time.perf_counter()
    js = os.path.join(out_dir, f"{tag}.json")
    groups = [f"--atol-for={g}={t}" for g, t in ATOL.items()]
    r = subprocess.run(
        [binary, "compare", theirs, ours, "--rtol", str(RTOL), "--atol", "0", *groups, "--json", js],
        capture_output=True,
        text=True,
    )
    res = json.load(open(js))
    worst = {}
    for t in res["tensors"]:
        g = next((p for p in ATOL if t["name"].startswith(p)), None)
        if g is None:
            continue
        worst[g] = max(worst.get(g, 0.0), t["max_abs"])
    missing = [n for n in res["only_in_a"] + res["only_in_b"] if not n.startswith("param.")]
    ok = r.returncode == 0 and not missing
    line = (
        f"{'PASS' if ok else 'FAIL'} {tag:<40} tensors {len(res['tensors']):>4}  "
        + "  ".join(f"{g}max|Δ| {worst.get(g, 0):.1e}" for g in ATOL)
        + f"  ours {t1 - t0:.1f} s, port {t2 - t1:.1f} s"
    )
    if not ok:
        line += f"\n     first divergence: {res['first_divergence']}; missing: {missing}"
    print(line, flush=True)
    for f in (ours, theirs):
        if ok and os.path.getsize(f) > 50_000_000:
            os.remove(f)  # keep the disk: the large traces only matter when a case fails
    return ok


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bin", required=True, help="the go-n3rdet binary")
    ap.add_argument("--out", required=True, help="folder for the traces and comparisons")
    ap.add_argument("--configs", default="tiny", help="comma-separated presets or TOML files")
    ap.add_argument(
        "--rows",
        default="all",
        help="'all', 'none' (the config alone) or comma-separated rows (the config alone is always checked)",
    )
    ap.add_argument("--checkpoint", help="trace from this checkpoint's parameters (go-n3rdet trace --checkpoint)")
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    rows = [None]
    if a.rows == "all":
        rows += rows_of(a.bin)
    else:
        rows += [r for r in a.rows.split(",") if r != "none"]
    fails = 0
    for config in a.configs.split(","):
        for row in rows:
            fails += not check(a.bin, a.out, config, row, a.checkpoint)
    print(f"{fails} of {len(rows) * len(a.configs.split(','))} cases failed")
    sys.exit(1 if fails else 0)


if __name__ == "__main__":
    main()
