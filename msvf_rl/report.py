"""Tables and learning curves over seed sweeps.

``python -m msvf_rl.report outputs/ [multirun/] --out report [--epoch 300]`` writes
``<out>/tables.md`` (thesis tables 5.1/5.2 form, mean ± 95 % CI over seeds, thesis values in
brackets; the methods ranked per task beside the thesis' ranking) and ``<out>/learning_curves_<block>.png``.
A seed trained twice counts once (the latest run that finished an epoch; the others are listed),
and evaluations with different episode counts are not averaged (the cell says so).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from msvf_rl.experiments.curves import plot_learning_curves
from msvf_rl.training.cli import default_sigpipe
from msvf_rl.training.report import cost_markdown, duplicates_markdown, find_runs, ordering_markdown, tables_markdown


def _option_hint(missing: list[str]) -> str:
    """evaluate and record take ``run=<dir>``; report takes the directories themselves and
    ``--out``/``--epoch``: name the spelling meant when a ``key=value`` word was typed."""
    for word in missing:
        key, sep, value = word.partition("=")
        if not sep:
            continue
        if key in ("out", "epoch"):
            return f" (options are written --{key} {value})"
        return f" (give the directories themselves: python -m msvf_rl.report {value})"
    return ""


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="msvf_rl.report", description=__doc__.split("\n\n")[0])
    p.add_argument("dirs", nargs="+", type=Path, help="run or sweep directories to search for runs")
    p.add_argument("--out", type=Path, default=Path("report"),
                   help="directory for tables.md and the learning-curve PNGs (default: ./report)")
    p.add_argument("--epoch", type=int, default=None, help="epoch of the tables (default: last common)")
    p.add_argument("--no-thesis", action="store_true", help="leave out the thesis' reference values")
    args = p.parse_args(argv)
    missing = [str(d) for d in args.dirs if not d.exists()]
    if missing:
        p.error(f"directory not found: {', '.join(missing)}{_option_hint(missing)}")
    runs = find_runs(args.dirs)
    if not runs:
        p.error(f"no runs (directories with config.yaml) under {', '.join(map(str, args.dirs))}")
    if args.epoch is not None:
        have = sorted({e for r in runs for e in (r.evals or r.curve)})
        if args.epoch not in have:  # the tables were all "-" without a word
            p.error(f"--epoch {args.epoch}: no run has a result at that epoch; epochs with results: "
                    f"{have or 'none (evaluate the runs first)'}")
    args.out.mkdir(parents=True, exist_ok=True)
    md = "# Results\n\n" + tables_markdown(runs, args.epoch, not args.no_thesis)
    ordering = ordering_markdown(runs, (args.epoch,))
    if ordering:
        md += "\n## Method ordering (mean steps to insert; thesis table 5.1 beside)\n\n" + ordering
    duplicates = duplicates_markdown(runs)
    if duplicates:
        rule = "Seeds trained more than once count once (the latest run that finished an epoch):"
        md += f"\n## Runs not counted\n\n{rule}\n\n" + duplicates
        print(f"msvf_rl.report: {rule[0].lower()}{rule[1:]}\n{duplicates}",
              end="", file=sys.stderr)
    md += "\n## Cost\n\n" + cost_markdown(runs) + "\n"
    (args.out / "tables.md").write_text(md)
    pngs = plot_learning_curves(runs, args.out)
    print(md)
    print(f"msvf_rl.report: wrote {args.out / 'tables.md'} and {len(pngs)} learning-curve PNGs", file=sys.stderr)
    return 0


if __name__ == "__main__":
    default_sigpipe()
    raise SystemExit(main())
