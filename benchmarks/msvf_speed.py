"""MSVF speed: analytic forward-mode J_F versus the torch.func jacfwd+vmap reference.

Targets (R3xSO3, 10 Euler steps): forward+backward of a batch of 1,000 <= 50 ms; forward-only
batch of 100 <= 5 ms. Timings are medians over repeats; on a shared machine they are noisy.

    OMP_NUM_THREADS=1 python benchmarks/msvf_speed.py [--threads N] [--repeats R]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from msvf_rl.geometry import goal_tangent_to_world
from msvf_rl.modules import MSVFNominal


def reference_forward(m: MSVFNominal, x: torch.Tensor) -> torch.Tensor:
    """Same command, J_F from torch.func.jacfwd + vmap instead of the analytic propagation."""
    y = m.flow(x)
    jac = torch.func.vmap(torch.func.jacfwd(lambda v: m.flow(v.unsqueeze(0)).squeeze(0)))(x)
    z = torch.linalg.solve(jac, m.latent_field(y))
    return goal_tangent_to_world(x, z, m.manifold)


def median_ms(fn, repeats: int) -> float:
    for _ in range(3):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--manifold", default="R3xSO3")
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--solver", default="euler")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    m = MSVFNominal(args.manifold, steps=args.steps, solver=args.solver)
    n = m.dim
    x_big, x_small = torch.randn(1000, n), torch.randn(100, n)

    diff = (m(x_big) - reference_forward(m, x_big)).abs().max().item()

    def fwd_bwd(f):
        def run():
            m.zero_grad(set_to_none=True)
            f(x_big).square().sum().backward()
        return run

    def fwd(f):
        def run():
            with torch.no_grad():
                f(x_small)
        return run

    ref = lambda x: reference_forward(m, x)  # noqa: E731
    rows = [
        ("forward+backward, batch 1000", median_ms(fwd_bwd(m), args.repeats),
         median_ms(fwd_bwd(ref), max(5, args.repeats // 3)), 50.0),
        ("forward only,     batch 100 ", median_ms(fwd(m), args.repeats),
         median_ms(fwd(ref), args.repeats), 5.0),
    ]
    print(f"MSVFNominal({args.manifold}, steps={args.steps}, solver={args.solver}), "
          f"torch {torch.__version__}, {torch.get_num_threads()} thread(s)")
    print(f"max |analytic - jacfwd+vmap| command difference: {diff:.2e}")
    print(f"{'':30s} {'analytic':>10s} {'jacfwd+vmap':>12s} {'target':>8s}")
    for name, ours, theirs, target in rows:
        flag = "ok" if ours <= target else "MISSED"
        print(f"{name:30s} {ours:8.2f}ms {theirs:10.2f}ms {target:6.0f}ms  {flag}")


if __name__ == "__main__":
    main()
