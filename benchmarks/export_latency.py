"""Batch-1 latency of the deterministic MSVF + residual actor, per manifold and format, one thread.

``OMP_NUM_THREADS=1 python benchmarks/export_latency.py [--calls 10000] [--slow-calls 1000]
[--no-compile] [--runs R2xSO2=<run_dir>,R3xSO3=<run_dir>]``

For each task manifold (R2xSO2: the archived Box2D baseline, R3xSO3: the archived Box3D VIC
run, both msvf_residual seed 0 at epoch 300) it exports the policy (``msvf_rl.export``, into
a temporary directory) and times one call at batch 1, after a warm-up, in each format:

- ``eager``: the actor's mean in PyTorch eager (with its input checks: what training and
  ``evaluate`` run);
- ``compile``: ``torch.compile(fullgraph=True)`` of the export-ready module (baked weights,
  unrolled solve); compile time printed separately;
- ``pt2``: ``torch.export.load(...).module()`` (needs torch only);
- ``onnxruntime``: the .onnx in an onnxruntime session with one intra- and inter-op thread
  (needs onnxruntime only).

Prints median and p99 per format, side by side. onnxruntime and compile get ``--calls`` calls
(10,000 by default, the issue's protocol); eager and pt2, which run ~1,000 aten ops through
Python at 5-20 ms a call, get ``--slow-calls`` (default 1,000; ``--slow-calls 10000`` for the
full protocol, a few minutes more). The export and the torch.compile of each manifold take most
of the 1-3 minutes the defaults run (``--no-compile`` skips compile). Quiet-machine numbers go
to docs/benchmarks.md ("Deployment").
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

from msvf_rl.export import (deterministic_policy, export_onnx, export_pt2, random_observations,  # noqa: E402
                            run_onnx, run_pt2)

REPO = Path(__file__).resolve().parents[1]
RUNS = {
    "R2xSO2": REPO / "docs/results/runs/box2d_baseline/msvf_residual/seed_0",
    "R3xSO3": REPO / "docs/results/runs/box3d_vic/msvf_residual/seed_0",
}


def time_calls(fn, inputs, calls: int, warmup: int = 50) -> list[float]:
    """Per-call wall times in ms."""
    with torch.no_grad():
        for _ in range(warmup):
            fn(*inputs)
        out = []
        for _ in range(calls):
            t0 = time.perf_counter_ns()
            fn(*inputs)
            out.append((time.perf_counter_ns() - t0) * 1e-6)
    return out


def summary(ms: list[float]) -> tuple[float, float]:
    s = sorted(ms)
    return statistics.median(s), s[min(len(s) - 1, int(round(0.99 * (len(s) - 1))))]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=10_000)
    ap.add_argument("--slow-calls", type=int, default=1_000, help="calls for eager and pt2")
    ap.add_argument("--no-compile", action="store_true")
    ap.add_argument("--runs", default="", help="manifold=run_dir,... to time other runs")
    args = ap.parse_args()
    torch.set_num_threads(1)
    runs = dict(RUNS)
    for item in filter(None, args.runs.split(",")):
        k, _, v = item.partition("=")
        runs[k] = Path(v)

    from msvf_rl.api import load_policy

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for manifold, run_dir in runs.items():
            loaded = load_policy(run_dir)
            keys = loaded.input_keys
            obs = random_observations(loaded.info, keys, 1, seed=3)
            export_ready = deterministic_policy(loaded.actor, for_export=True)
            example = random_observations(loaded.info, keys, 4, seed=1)
            pt2, onnx = Path(tmp) / f"{manifold}.pt2", Path(tmp) / f"{manifold}.onnx"
            export_pt2(export_ready, example, pt2)
            export_onnx(export_ready, example, onnx)
            fns = {"eager": (loaded.deterministic, args.slow_calls)}
            if not args.no_compile:
                compiled = torch.compile(export_ready, fullgraph=True, dynamic=False)
                t0 = time.perf_counter()
                with torch.no_grad():
                    compiled(*obs)
                print(f"{manifold}: torch.compile took {time.perf_counter() - t0:.1f} s", flush=True)
                fns["compile"] = (compiled, args.calls)
            fns["pt2"] = (run_pt2(pt2), args.slow_calls)
            fns["onnxruntime"] = (run_onnx(onnx, threads=1), args.calls)
            label = f"{manifold} ({loaded.cfg.env.name}, {loaded.cfg.policy.method}, action {loaded.info['command_dim']}"
            label += f"+{loaded.info['gain_dim']})"
            for fmt, (fn, calls) in fns.items():
                med, p99 = summary(time_calls(fn, obs, calls))
                rows.append((label, fmt, calls, med, p99))
                print(f"{label:45s} {fmt:12s} {calls:6d} calls  median {med:8.3f} ms  p99 {p99:8.3f} ms", flush=True)

    print("\nbatch-1 latency, one thread (ms)")
    fmts = list(dict.fromkeys(r[1] for r in rows))
    print(f"{'manifold':45s}" + "".join(f"{f:>22s}" for f in fmts))
    for label in dict.fromkeys(r[0] for r in rows):
        cells = {r[1]: f"{r[3]:.3f} / {r[4]:.3f}" for r in rows if r[0] == label}
        print(f"{label:45s}" + "".join(f"{cells.get(f, '-'):>22s}" for f in fmts))
    print("(median / p99)")


if __name__ == "__main__":
    main()
