"""Runs the PyTorch port on a trace written by `go-n3rdet trace` and writes the port's own trace.

    python interop/pytorch/run_trace.py ours.safetensors torch.safetensors
    go-n3rdet compare torch.safetensors ours.safetensors --rtol 1e-9

The port computes in float64 whatever the trace's element type (docs/trace-format.md).
"""

import sys
import time

from go_n3rdet_torch import run_trace

if __name__ == "__main__":
    if len(sys.argv) != 3:
        raise SystemExit(__doc__)
    t0 = time.perf_counter()
    run_trace(sys.argv[1], sys.argv[2])
    print(f"wrote {sys.argv[2]} in {time.perf_counter() - t0:.2f} s")
