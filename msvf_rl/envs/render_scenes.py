"""Offscreen PNGs of the Franka scenes (robot, held piece, fixture).

    python -m msvf_rl.envs.render_scenes --out docs/

writes ``<task>.png`` (whole scene, rest pose) and ``<task>_close.png`` (the piece held 7 cm
above its inserted pose, moved there by the task's own OSC) for each task.

MuJoCo picks its GL backend from ``MUJOCO_GL`` when it is first imported, and importing this
module's package already imports it; so unless ``MUJOCO_GL`` is set, the command re-runs
itself in a subprocess per backend, EGL first, then OSMesa. Headless Debian needs
``libegl1 libegl-mesa0 libgl1-mesa-dri`` (EGL) or ``libosmesa6`` (OSMesa).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

BACKENDS = ("egl", "osmesa")
TASKS = ("franka_box", "franka_ubongo")
CAMERAS = {"": "franka", "_close": "close"}


def render(tasks, out: Path, width: int, height: int) -> list[Path]:
    import mujoco
    import numpy as np

    from msvf_rl.envs.panda import Q_REST
    from msvf_rl.envs.registry import make_composer_env

    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name in tasks:
        env = make_composer_env(name, seed=0)
        env.reset()
        task, physics = env.task, env.physics
        physics.data.qpos[task._qpos_ids] = Q_REST  # the nominal rest pose, no start noise
        physics.forward()
        m, d = physics.model.ptr, physics.data.ptr
        m.vis.global_.offwidth = max(m.vis.global_.offwidth, width)
        m.vis.global_.offheight = max(m.vis.global_.offheight, height)
        renderer = mujoco.Renderer(m, height=height, width=width)
        try:
            for suffix, camera in CAMERAS.items():
                if camera == "close":
                    _hover_above_goal(env, height=0.07)
                renderer.update_scene(d, camera=camera)
                image = renderer.render()
                if not np.any(image):
                    raise RuntimeError(f"{name}/{camera}: the rendered image is all black")
                path = out / f"{name}{suffix}.png"
                _write_png(path, image)
                written.append(path)
        finally:
            renderer.close()
        env.close()
    return written


def _hover_above_goal(env, height: float, steps: int = 100) -> None:
    """Servo the object to ``height`` above its goal pose (pose error as the command)."""
    import numpy as np

    from msvf_rl.envs.task_base import control_step, rotation_error

    task = env.task
    for _ in range(steps):
        pose = task.pose
        # The rotation vector's axis is the same in the world and object frames.
        control_step(env, np.concatenate([[0.0, 0.0, height] - pose[:3],
                                          -rotation_error(pose, "R3xSO3")]))
    env.physics.forward()


def _write_png(path: Path, image) -> None:
    import imageio.v3 as iio

    iio.imwrite(path, image)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("docs"))
    p.add_argument("--tasks", nargs="+", default=list(TASKS))
    p.add_argument("--width", type=int, default=960)
    p.add_argument("--height", type=int, default=720)
    args = p.parse_args(argv)
    if os.environ.get("MUJOCO_GL"):
        for path in render(args.tasks, args.out, args.width, args.height):
            print(f"wrote {path}")
        return 0
    errors = []
    cli = sys.argv[1:] if argv is None else list(argv)
    for backend in BACKENDS:
        env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend)
        cmd = [sys.executable, "-m", "msvf_rl.envs.render_scenes", *cli]
        result = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if result.returncode == 0:
            print(result.stdout, end="")
            print(f"(MUJOCO_GL={backend})")
            return 0
        errors.append(f"MUJOCO_GL={backend}: {result.stderr.strip().splitlines()[-1:]}")
    print("offscreen rendering failed with every backend:\n  " + "\n  ".join(errors)
          + "\nInstall libegl1 libegl-mesa0 libgl1-mesa-dri (EGL) or libosmesa6 (OSMesa).",
          file=sys.stderr)
    return 1


if __name__ == "__main__":
    from msvf_rl.training.cli import default_sigpipe

    default_sigpipe()
    sys.exit(main())
