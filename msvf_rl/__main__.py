"""``python -m msvf_rl``: the commands, one line each; ``python -m msvf_rl <command> [args]``
runs ``python -m msvf_rl.<command> [args]``.

Without this, ``python -m msvf_rl`` (the first thing many new users type) answered "No module
named msvf_rl.__main__" and named none of the commands.
"""

from __future__ import annotations

import runpy
import sys

# command -> (module, what it does); the order a user meets them in
COMMANDS: dict[str, tuple[str, str]] = {
    "train": ("msvf_rl.train", "train a policy (Hydra: env=, policy=, vic=, algo=, -m sweeps, resume=)"),
    "evaluate": ("msvf_rl.evaluate", "evaluate a run's snapshots with the thesis protocol (run=<dir>)"),
    "report": ("msvf_rl.report", "tables and learning curves over runs and seeds (<dir> --out <dir>)"),
    "record": ("msvf_rl.record", "MCAP recordings and videos of a trained policy (run=<dir>)"),
    "plot_fields": ("msvf_rl.plot_fields", "vector fields of a Box2D policy (run=<dir>)"),
    "plot_gains": ("msvf_rl.plot_gains", "learned stiffness over one episode of a vic=true run (run=<dir>)"),
    "export": ("msvf_rl.export", "the deterministic policy as a .pt2 / .onnx artifact (run=<dir>)"),
    "demos": ("msvf_rl.demos", "scripted demonstrations of a task (env=<task> episodes=K out=<dir>)"),
    "pretrain": ("msvf_rl.pretrain", "fit an MSVF prior to demonstrations (demos=<dir|file.mcap>)"),
    "experiments": ("msvf_rl.experiments", "the studies: grid, ablation, offpolicy, priors"),
    "render_scenes": ("msvf_rl.envs.render_scenes", "offscreen PNGs of the Franka scenes (--out <dir>)"),
}


def usage() -> str:
    width = max(map(len, COMMANDS))
    lines = ["usage: python -m msvf_rl <command> [args]   (the same as python -m <module> [args])", "",
             "commands:"]
    lines += [f"  {name:<{width}}  {what}" for name, (_, what) in COMMANDS.items()]
    lines += ["", "python -m msvf_rl <command> --help describes a command's options."]
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        from msvf_rl.registry import did_you_mean
        from msvf_rl.training.cli import fail

        fail("msvf_rl", f"unknown command {name!r}{did_you_mean(name, COMMANDS)}; the commands are: {', '.join(COMMANDS)}")
    module = COMMANDS[name][0]
    sys.argv = [sys.argv[0], *rest]  # run_module sets argv[0] to the module's file, as python -m does
    runpy.run_module(module, run_name="__main__", alter_sys=True)
    return 0


if __name__ == "__main__":
    from msvf_rl.training.cli import default_sigpipe

    default_sigpipe()
    raise SystemExit(main(sys.argv[1:]))
