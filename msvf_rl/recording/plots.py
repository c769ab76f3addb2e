"""Vector-field plots of 2-D policies (thesis fig. 4.3) and learned-gain plots (thesis fig. 5.8).

The plotting functions take plain callables and arrays; ``policy_fields`` turns an actor into
those callables. Figures are drawn with matplotlib's object API on the Agg canvas, so nothing
depends on a display or on pyplot's global state.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np
import torch

from msvf_rl import registry
from msvf_rl.control.osc import STIFFNESS_FACTORS

Field = Callable[[np.ndarray], np.ndarray]  # (N, 2) positions -> (N, 2) velocity commands

GAIN_LABELS = {3: ("x", "y", "theta"), 6: ("x", "y", "z", "rx", "ry", "rz")}


def _figure(ncols: int, nrows: int = 1, size=(4.2, 4.0)):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(size[0] * ncols, size[1] * nrows), layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.subplots(nrows, ncols, squeeze=False)


def _save(fig, path: str | Path | None):
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=120)
    return fig


def plot_vector_fields(
    fields: Mapping[str, Field],
    trajectories: Sequence[np.ndarray] = (),
    rects: Sequence[tuple] = (),
    extent: tuple[float, float, float, float] = (-1.0, 1.0, -1.0, 1.0),
    resolution: int = 41,
    path: str | Path | None = None,
):
    """One streamline panel per field over the x-y workspace, coloured by speed.

    trajectories: (T, 2) arrays of positions drawn on every panel (start marked with a dot).
    rects: obstacles as (centre (2,), full size (2,), rgba) drawn under the streamlines.
    """
    from matplotlib.patches import Rectangle

    x0, x1, y0, y1 = extent
    X, Y = np.meshgrid(np.linspace(x0, x1, resolution), np.linspace(y0, y1, resolution))
    points = np.stack([X.ravel(), Y.ravel()], axis=-1)
    fig, axes = _figure(len(fields))
    for ax, (title, field) in zip(axes[0], fields.items()):
        v = np.asarray(field(points), dtype=float).reshape(resolution, resolution, 2)
        speed = np.linalg.norm(v, axis=-1)
        for centre, size, rgba in rects:
            ax.add_patch(Rectangle((centre[0] - size[0] / 2, centre[1] - size[1] / 2), size[0], size[1],
                                   facecolor=rgba, edgecolor="none", alpha=0.6, zorder=0))
        ax.streamplot(X, Y, v[..., 0], v[..., 1], color=speed, cmap="viridis", density=1.2,
                      linewidth=0.8, arrowsize=0.8, zorder=1)
        for traj in trajectories:
            traj = np.asarray(traj)
            ax.plot(traj[:, 0], traj[:, 1], color="tab:red", linewidth=1.4, zorder=2)
            ax.plot(traj[0, 0], traj[0, 1], "o", color="tab:red", markersize=3, zorder=2)
        ax.plot(0.0, 0.0, "*", color="black", markersize=10, zorder=3)
        ax.set(title=title, xlim=(x0, x1), ylim=(y0, y1), xlabel="x [m]", ylabel="y [m]", aspect="equal")
    return _save(fig, path)


def plot_gains(gains: np.ndarray, dt: float, labels: Sequence[str] | None = None,
               title: str = "", path: str | Path | None = None):
    """Gain actions (tanh values in [-1, 1]) of one episode over time, one line per dimension;
    the right axis shows the stiffness factor K / K_nominal the env maps them to (linear,
    [-1, 1] -> [0.5, 2], msvf_rl.control.stiffness_from_action)."""
    gains = np.asarray(gains, dtype=float)
    labels = labels or GAIN_LABELS.get(gains.shape[1]) or [str(i) for i in range(gains.shape[1])]
    t = np.arange(len(gains)) * dt
    fig, axes = _figure(1, size=(7.0, 3.6))
    ax = axes[0, 0]
    for i, label in enumerate(labels):
        ax.plot(t, gains[:, i], label=label, linewidth=1.3)
    ax.set(xlabel="time [s]", ylabel="gain action (tanh)", ylim=(-1.05, 1.05), title=title)
    ax.axhline(0.0, color="grey", linewidth=0.6)
    # the env's map (stiffness_from_action), unclipped here so that the axis stays invertible
    low, high = STIFFNESS_FACTORS
    mid, half = (low + high) / 2, (high - low) / 2
    ax.secondary_yaxis("right", functions=(lambda a: mid + half * a, lambda k: (k - mid) / half)
                       ).set_ylabel("K / K nominal")
    ax.legend(loc="best", ncol=len(labels), fontsize="small")
    return _save(fig, path)


# ----------------------------------------------------------------------------- from an actor
def _actor_outputs(actor, manifold: str, pose_dim: int, extra: Mapping[str, int]):
    """``xy (N, 2) -> actor TensorDict`` at theta = 0 (the goal orientation)."""
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from msvf_rl.geometry import TANGENT_DIM

    tangent = TANGENT_DIM[manifold]

    def run(xy: np.ndarray):
        n = len(xy)
        pose = torch.zeros(n, pose_dim)
        pose[:, :2] = torch.as_tensor(xy, dtype=torch.float32)
        # With the goal at the identity and theta = 0 the goal-frame log map is the identity
        # on (x, y, theta): x_hat = pose[:tangent].
        td = TensorDict({"pose": pose, "x_hat": pose[:, :tangent].clone(),
                         **{k: torch.zeros(n, d) for k, d in extra.items()}}, batch_size=[n])
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            return actor(td)

    return run


def policy_fields(actor, method: str, manifold: str, pose_dim: int,
                  extra: Mapping[str, int] | None = None) -> dict[str, Field]:
    """The linear nominal field, the policy's learned nominal (MSVF methods) and its full mean
    (nominal + residual) as x-y fields at theta = 0. ``extra``: other actor inputs (e.g.
    ``{"force_normalised": 3}``), set to zero (free space, no contact)."""
    parts = registry.method(method)
    run = _actor_outputs(actor, manifold, pose_dim, extra or {})
    fields: dict[str, Field] = {r"linear nominal $-\hat{x}$": lambda xy: -np.asarray(xy)}
    if parts.has_msvf:
        fields["MSVF nominal"] = lambda xy: run(xy)["nominal"][:, :2].numpy()
    if parts.residual:
        name = "MLP policy" if parts.nominal is None else "nominal + residual"
        fields[name] = lambda xy: run(xy)["loc"][:, :2].numpy()
    return fields
