"""Headless offscreen rendering of episodes to MP4 (imageio-ffmpeg) or GIF.

MuJoCo picks its OpenGL backend from ``MUJOCO_GL`` when ``mujoco`` is first imported;
``msvf_rl.configure_headless_gl`` (run on ``import msvf_rl``) sets it: EGL when libEGL is
installed, else OSMesa. Note ``torchrl.envs`` imports mujoco too (it probes for
``mujoco.mjx``), so import msvf_rl before torchrl in scripts that render.
"""

from __future__ import annotations

from msvf_rl import configure_headless_gl  # noqa: F401  (re-exported)

from pathlib import Path

import numpy as np

class FrameRenderer:
    """Renders a physics' current state from a named camera; ``close()`` frees the GL context
    (a context manager). Takes MuJoCo's ``MjModel``/``MjData`` so it works on any physics."""

    def __init__(self, model, camera: str | int = -1, height: int = 240, width: int = 320):
        import mujoco

        from msvf_rl import missed_gl_advice

        try:
            self._renderer = mujoco.Renderer(model, height=height, width=width)
        except Exception as exc:  # noqa: BLE001 -- mujoco.FatalError, glfw.GLFWError without a display, ...
            advice = missed_gl_advice()
            if advice is None:
                raise
            raise RuntimeError(f"offscreen rendering failed ({exc}): {advice}") from None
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
