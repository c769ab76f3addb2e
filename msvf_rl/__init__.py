"""msvf-rl: residual reinforcement learning with learnable stable priors (MSVF) on TorchRL."""

import ctypes.util
import logging
import os
import sys

__version__ = "0.1.0"


def configure_headless_gl() -> str | None:
    """Choose MuJoCo's offscreen OpenGL backend: ``MUJOCO_GL`` / ``PYOPENGL_PLATFORM``.

    MuJoCo reads ``MUJOCO_GL`` when it is first imported (dm_control and ``torchrl.envs``
    import it), so this runs when ``msvf_rl`` itself is imported. EGL when libEGL is installed
    (Debian: libegl1, libegl-mesa0, libgl1-mesa-dri; Mesa's llvmpipe renders on the CPU),
    else OSMesa (libosmesa6). A value the user already set wins. Without it, dm_control falls
    back to GLFW, which needs a display. Returns the backend, or None when mujoco was already
    imported without ``MUJOCO_GL`` (too late for this process).
    """
    global _MISSED_GL_BACKEND
    backend = os.environ.get("MUJOCO_GL")
    if not backend:
        backend = "egl" if ctypes.util.find_library("EGL") else "osmesa"
        if "mujoco" in sys.modules:
            # Only rendering needs the backend: FrameRenderer says so if it fails, instead of a
            # warning in every pipeline that imported torchrl (which imports mujoco) first.
            _MISSED_GL_BACKEND = backend
            return None
        os.environ["MUJOCO_GL"] = backend
    os.environ.setdefault("PYOPENGL_PLATFORM", backend)
    return backend


_MISSED_GL_BACKEND: str | None = None


def missed_gl_advice() -> str | None:
    """Why offscreen rendering may fail in this process, or None: mujoco was imported before
    ``msvf_rl`` without ``MUJOCO_GL``, so it chose a backend that needs a display (GLFW)."""
    if _MISSED_GL_BACKEND is None:
        return None
    return (f"mujoco was imported before msvf_rl (torchrl imports it) without MUJOCO_GL, so its GL backend needs a "
            f"display: set MUJOCO_GL={_MISSED_GL_BACKEND} in the environment, or import msvf_rl first")


configure_headless_gl()
# Hydra's job logging shows every library logger's INFO lines; these open every run and say
# nothing a user can act on (PyOpenGL without its optional accelerator module; dm_control via
# absl: the GL backend chosen above and MuJoCo's version). Their warnings and errors still show.
for _name in ("OpenGL.acceleratesupport", "absl"):
    logging.getLogger(_name).setLevel(logging.WARNING)

# The Python API (msvf_rl/api.py; README "Python API"), imported on first use so that
# ``import msvf_rl`` stays light (no torchrl/Hydra until needed).
_API = ("compose_config", "build_env", "build_actor", "load_policy")
__all__ = ["__version__", "configure_headless_gl", *_API, "export_policy", "register_task"]


def __getattr__(name):
    if name == "register_task":  # msvf_rl/registry.py: add a task under a new env.name
        from msvf_rl.registry import register_task

        return register_task
    if name == "export_policy":
        from msvf_rl.export import export_policy

        return export_policy
    if name in _API:
        from msvf_rl import api

        return getattr(api, name)
    raise AttributeError(f"module 'msvf_rl' has no attribute {name!r}")
