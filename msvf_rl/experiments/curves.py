"""Learning curves (thesis figs. 5.4-5.7): success rate and steps to insert per snapshot, one
PNG per table block, a panel per env, methods overlaid.

A success rate's band is a 95 % Wilson score interval of the rate pooled over the episodes of
every seed (k successes of n episodes in all): it stays inside [0, 1] and is not degenerate at
0/n or n/n, where a t-interval over two or three seeds gave bands from -3 to 4 or of zero width.
It counts the episodes as independent trials, so it leaves out how much seeds differ; the steps'
band is the 95 % t-interval of the mean over seeds.
"""

from __future__ import annotations

import math
import re
import textwrap
from pathlib import Path

from msvf_rl.training.config import METHODS
from msvf_rl.training.report import Run, mean_ci95, rows_of, table_rows, task_order

Z95 = 1.959963984540054  # the standard normal's 0.975 quantile
BAND_CAPTION = ("success rate: the rate pooled over every seed's episodes with its 95 % Wilson score interval "
                "(episodes counted as independent trials); steps to insert: mean and 95 % t-interval over seeds")


def wilson_interval(successes: int, episodes: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a success rate ``successes / episodes`` (inside [0, 1])."""
    if not (isinstance(episodes, int) and episodes > 0):
        raise ValueError(f"episodes={episodes!r} is not valid; give a positive integer")
    if not 0 <= successes <= episodes:
        raise ValueError(f"successes={successes!r} is not valid; give a count in 0..episodes={episodes}")
    p, z2 = successes / episodes, z * z
    denom = 1.0 + z2 / episodes
    centre = (p + z2 / (2 * episodes)) / denom
    half = z * math.sqrt(p * (1.0 - p) / episodes + z2 / (4 * episodes * episodes)) / denom
    # The bounds are exactly 0 at k = 0 and 1 at k = n (centre == half there, up to rounding),
    # and inside [0, 1] otherwise: the clamps only remove rounding.
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == episodes else min(1.0, centre + half)
    return low, high


def pooled_success(results: list[dict]) -> tuple[float, float, float]:
    """``(rate, low, high)`` of evaluation results (one per seed, each with ``success_rate`` and
    ``episodes``): the rate over all their episodes and its 95 % Wilson interval. Results that
    do not say their episode count (training-batch success from metrics.csv) give the mean rate
    and no interval (nan, nan)."""
    if not results:
        raise ValueError("pooled_success needs at least one result")
    if any(not isinstance(x.get("episodes"), int) for x in results):
        return sum(x["success_rate"] for x in results) / len(results), math.nan, math.nan
    episodes = sum(x["episodes"] for x in results)
    # success_rate is successes / episodes of each result: round back to its count
    successes = sum(round(x["success_rate"] * x["episodes"]) for x in results)
    return (successes / episodes, *wilson_interval(successes, episodes))


def mean_band(values: list[float]) -> tuple[float, float, float]:
    """``(mean, mean - ci, mean + ci)`` with the 95 % t-interval over seeds (zero width for one seed)."""
    m, ci = mean_ci95(values)
    ci = 0.0 if math.isnan(ci) else ci
    return m, m - ci, m + ci


def curve(runs: list[Run], key: str) -> tuple[list[int], list[tuple[float, float, float]]]:
    """The epochs every run of ``runs`` has a result at and, per epoch, the (value, low, high)
    plotted for ``key``: ``pooled_success`` for "success_rate", ``mean_band`` otherwise."""
    epochs = sorted(set.intersection(*[set(r.curve) for r in runs]))
    if key == "success_rate":
        return epochs, [pooled_success([r.curve[ep] for r in runs]) for ep in epochs]
    return epochs, [mean_band([r.curve[ep][key] for r in runs]) for ep in epochs]


def plot_learning_curves(runs: list[Run], out_dir: Path, variant_rows: bool = False) -> list[Path]:
    """One PNG per block: a panel per env, methods overlaid, each with its 95 % band; with
    ``variant_rows`` a variant block's runs are dashed curves in their base block's figure
    (msvf_rl.training.report.table_rows, as the tables show them)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    groups, method_of = table_rows([r for r in runs if r.curve], variant_rows)
    for block in sorted({k[0] for k in groups}):
        envs = task_order(k[1] for k in groups if k[0] == block)
        rows = rows_of(groups, method_of, block)
        if not envs:
            continue
        fig, axes = plt.subplots(2, len(envs), figsize=(max(4.2 * len(envs), 5.0), 6.8), squeeze=False)
        for j, e in enumerate(envs):
            for row in rows:
                rs = groups.get((block, e, row), [])
                if not rs:
                    continue
                for i, key in enumerate(("success_rate", "mean_steps")):
                    epochs, stats = curve(rs, key)
                    ax = axes[i][j]
                    (line,) = ax.plot(epochs, [s[0] for s in stats], marker="o", ms=3, label=f"{row} (n={len(rs)})",
                                      color=f"C{METHODS.index(method_of[row])}",  # one colour per method
                                      linestyle="-" if row == method_of[row] else "--")
                    ax.fill_between(epochs, [s[1] for s in stats], [s[2] for s in stats],
                                    color=line.get_color(), alpha=0.2)
            axes[0][j].set_title(e)
            axes[0][j].set_ylabel("success rate")
            axes[0][j].set_ylim(-0.03, 1.03)
            axes[1][j].set_ylabel("steps to insert")
            axes[1][j].set_xlabel("epoch")
            axes[0][j].legend(fontsize=7)
        # wrapped to the figure's width: one task's figure cut the one-line title at both edges
        title = (f"{block}: 95 % bands; success: Wilson interval of the rate pooled over all seeds' episodes; "
                 "steps: t-interval of the mean over seeds")
        fig.suptitle("\n".join(textwrap.wrap(title, int(fig.get_figwidth() * 14))), fontsize=9)
        fig.tight_layout()
        # a variant block ("baseline [policy.nominal_limit=true]") as a name without spaces or brackets
        name = re.sub(r"[^\w.=-]+", "_", block).strip("_")
        path = out_dir / f"learning_curves_{name}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written
