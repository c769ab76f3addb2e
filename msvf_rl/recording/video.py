"""Headless offscreen rendering of episodes to MP4 (imageio-ffmpeg) or GIF.

MuJoCo picks its OpenGL backend from ``MUJOCO_GL`` when ``mujoco`` is first imported, so
``configure_headless_gl()`` must run before anything imports mujoco, dm_control or
``torchrl.envs`` (which imports mujoco while probing for ``mujoco.mjx``), and after torch
(STACK_NOTES: a CUDA torch imported after dm_control with EGL segfaulted). Choice: EGL
when libEGL is installed (Debian: libegl1, libegl-mesa0, libgl1-mesa-dri; Mesa's llvmpipe
renders on the CPU, a GPU driver is used where there is one), else OSMesa (libosmesa6).
A value already set by the user wins.
"""

from __future__ import annotations

import ctypes.util
import os
import sys
import warnings
from pathlib import Path

import numpy as np

# Fixed camera of each task (defined in msvf_rl/envs/entities.py and franka_tasks.py).
TASK_CAMERAS = {"box2d": "top", "box3d": "side", "franka_box": "franka", "franka_ubongo": "franka"}


def configure_headless_gl() -> str | None:
    """Set MUJOCO_GL / PYOPENGL_PLATFORM for offscreen rendering; returns the backend, or None
    (with a warning) when mujoco was imported first without MUJOCO_GL."""
    backend = os.environ.get("MUJOCO_GL")
    if not backend:
        backend = "egl" if ctypes.util.find_library("EGL") else "osmesa"
        if "mujoco" in sys.modules:
            # Too late for this process: mujoco has chosen its GL context already.
            warnings.warn(f"mujoco was imported before configure_headless_gl(); offscreen rendering may "
                          f"fail: set MUJOCO_GL={backend} in the environment", stacklevel=2)
            return None
        os.environ["MUJOCO_GL"] = backend
    os.environ.setdefault("PYOPENGL_PLATFORM", backend)
    return backend


class FrameRenderer:
    """Renders a physics' current state from a named camera; ``close()`` frees the GL context
    (a context manager). Takes MuJoCo's ``MjModel``/``MjData`` so it works on any physics."""

    def __init__(self, model, camera: str | int = -1, height: int = 240, width: int = 320):
        import mujoco

        self._renderer = mujoco.Renderer(model, height=height, width=width)
        self.camera = camera

    def render(self, data) -> np.ndarray:
        self._renderer.update_scene(data, camera=self.camera)
        return self._renderer.render().copy()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> FrameRenderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class VideoWriter:
    """Frames -> ``path``: ``.gif`` through imageio's GIF writer, anything else (``.mp4``)
    through ffmpeg (H.264, yuv420p so browsers and GitHub play it)."""

    def __init__(self, path: str | Path, fps: float):
        import imageio.v2 as imageio

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.suffix.lower() == ".gif":
            # GIF stores delays in 1/100 s: keep the duration exact in ms, loop forever.
            self._writer = imageio.get_writer(self.path, mode="I", duration=1000.0 / fps, loop=0)
        else:
            # macro_block_size 16 would rescale 320x240 frames with a warning; 8 divides them.
            self._writer = imageio.get_writer(self.path, fps=fps, codec="libx264", quality=7,
                                              pixelformat="yuv420p", macro_block_size=8)
        self.frames = 0

    def append(self, frame: np.ndarray) -> None:
        self._writer.append_data(frame)
        self.frames += 1

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
