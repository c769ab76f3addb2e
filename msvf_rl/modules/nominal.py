"""Nominal policies: the linear stable field and the manifold stable vector field (MSVF).

Both take ``x_hat``, the goal-frame tangent vector of the pose (layout ``(position...,
rotation...)``, see docs/ARCHITECTURE.md), and return the world-frame velocity command
``goal_tangent_to_world(x_hat, field(x_hat))``. ``field`` is the velocity in goal-frame tangent
coordinates, before the adjoint.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Sequence

import torch
from torch import nn

from msvf_rl.geometry import POSE_DIM, ROTATION_SLICE, TANGENT_DIM, goal_tangent_to_world
from msvf_rl.geometry.rotations import check_finite, check_quat, check_shape
from msvf_rl.modules.residual import check_features, is_traced

__all__ = ["LinearNominal", "MSVFNominal", "MSVF_OPTIONS", "ROTATION_SLICE", "PULLBACK_SOLVERS", "msvf_from_options",
           "solve_unrolled"]


# Explicit Runge-Kutta schemes in which stage i is evaluated at y + h * c_i * k_{i-1}
# (true for Euler and classic RK4): (c, b).
_SOLVERS: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {
    "euler": ((0.0,), (1.0,)),
    "rk4": ((0.0, 0.5, 0.5, 1.0), (1 / 6, 1 / 3, 1 / 3, 1 / 6)),
}
# Per-step Lipschitz budget h * Lip(f) must stay below this for each solver step to be
# invertible: Euler step y + h f(y) needs h L < 1; the RK4 increment is (e^{hL} - 1)-Lipschitz,
# so it needs h L < ln 2.
_KAPPA_LIMIT = {"euler": 1.0, "rk4": math.log(2.0)}

_SPEEDS = ("exp_tanh", "softplus", "min_softplus")
# How MSVFNominal solves J_F z = g: "lu" (torch.linalg.solve, the training default) or
# "unrolled" (solve_unrolled: plain tensor ops only, for torch.export / ONNX).
PULLBACK_SOLVERS = ("lu", "unrolled")
_CENTERS = ("construction", "penalty")
_LATENT_GAINS = ("isotropic", "diagonal")


def solve_unrolled(a: torch.Tensor, b: torch.Tensor):
    """``a x = b`` for a batch of small square systems, ``a`` (B, n, n), ``b`` (B, n), by
    Gauss-Jordan elimination with partial pivoting written out over the n columns (n <= 6
    here): only argmax, gather, where and arithmetic, so torch.export and every ONNX runtime
    take it (``linalg.solve``/``slogdet`` have no ONNX op) and it has no data-dependent
    branch. Returns ``(x, sign, logabsdet)`` of ``a`` as ``torch.linalg.slogdet`` (the pivot
    product and the row swaps), so a guard needs no second factorisation. A singular row gives
    sign 0 and a non-finite x, which the caller replaces (:meth:`MSVFNominal._pullback`).
    """
    n = a.shape[-1]
    m = torch.cat([a, b.unsqueeze(-1)], dim=-1)  # augmented (B, n, n + 1)
    rows = torch.arange(n, device=a.device)
    sign = torch.ones(a.shape[:-2], dtype=a.dtype, device=a.device)
    logabsdet = torch.zeros_like(sign)
    for k in range(n):
        p = m[:, k:, k].abs().argmax(-1) + k  # pivot row, (B,)
        row_p = m.gather(1, p[:, None, None].expand(-1, 1, n + 1))  # (B, 1, n + 1)
        row_k = m[:, k : k + 1, :]
        is_k = (rows == k)[None, :, None]
        is_p = (rows[None, :] == p[:, None])[:, :, None]
        # where (not arithmetic) so that the swap is exact
        m = torch.where(is_k, row_p, torch.where(is_p, row_k, m))
        sign = torch.where(p != k, -sign, sign)
        piv = m[:, k, k]
        sign = sign * torch.sign(piv)
        logabsdet = logabsdet + torch.log(piv.abs())
        row = m[:, k : k + 1, :] / piv[:, None, None]
        m = torch.where(is_k, row, m - m[:, :, k : k + 1] * row)
    return m[:, :, n], sign, logabsdet


def _check_manifold(manifold: str) -> int:
    if manifold not in TANGENT_DIM:
        raise ValueError(f"unknown manifold {manifold!r}; valid: {sorted(TANGENT_DIM)}")
    return TANGENT_DIM[manifold]


def _check_goal_pose(goal_pose: torch.Tensor | None, manifold: str) -> None:
    """Validated once here, so that forward need not check it per call."""
    if goal_pose is not None:
        check_shape(goal_pose, (POSE_DIM[manifold],), f"goal_pose on {manifold}")
        check_finite(goal_pose, f"goal_pose on {manifold}")
        if manifold == "R3xSO3":
            check_quat(goal_pose[..., 3:], "goal_pose quaternion")


def _to_world(x_hat, x_hat_dot, manifold, goal_pose):
    # The inputs were checked (check_features) or are traced: no value check in here, which
    # would be a data-dependent branch under vmap/compile/export.
    return goal_tangent_to_world(x_hat, x_hat_dot, manifold, goal_pose, validate=False)


class LinearNominal(nn.Module):
    """The hand-crafted stable field ``x_hat_dot = -x_hat`` (no parameters)."""

    def __init__(self, manifold: str, goal_pose: torch.Tensor | None = None) -> None:
        super().__init__()
        self.manifold = manifold
        self.dim = _check_manifold(manifold)
        _check_goal_pose(goal_pose, manifold)
        self.goal_pose = goal_pose

    def field(self, x_hat: torch.Tensor, *, validate: bool = True) -> torch.Tensor:
        check_features(x_hat, self.dim, f"LinearNominal({self.manifold}) x_hat", validate)
        return -x_hat

    def forward(self, x_hat: torch.Tensor, *, validate: bool = True) -> torch.Tensor:
        """World-frame command. ``validate=False`` skips the NaN/inf check of ``x_hat``
        (the caller checked it; skipped anyway under vmap/compile/export)."""
        return _to_world(x_hat, self.field(x_hat, validate=validate), self.manifold, self.goal_pose)


class MSVFNominal(nn.Module):
    r"""Manifold stable vector field ``x_dot = J_F(x)^{-1} g(F(x))`` (then the adjoint).

    Diffeomorphism ``F``: flow from ``y(0) = x_hat`` to ``y(1)`` of the neural ODE

        dy/dt = f(y, t) = d(y) * H~(y, t),      fixed step h = 1/steps (Euler or RK4)

    - ``d(y) = cos^2(theta/2) = (1 + cos theta)/2`` with theta the rotation angle of the rotation
      part of ``y`` (``d = 1`` on R^n): 1 at the goal, 0 at theta = pi, where ``F`` is therefore
      the identity. ``|d| <= 1`` and ``|grad d| = |sin theta|/2 <= 1/2``.
    - ``center="construction"`` (default): ``H~(y, t) = H(y, t) - H(0, t)``, so ``y = 0`` is a
      fixed point of every step and ``F(0) = 0`` holds throughout training (up to float
      rounding). ``center="penalty"`` (thesis): ``H~ = H``; ``F(0) = 0`` only through
      :meth:`fix_center_loss`.
    - ``lipschitz=True`` (default): ``H = c * tanh(MLP(y, t))`` where every MLP weight is used as
      ``W / max(1, sigma_max(W))`` (exact spectral norm, ``torch.linalg.matrix_norm(W, 2)``) and
      LeakyReLU is 1-Lipschitz, so ``H`` is c-Lipschitz and ``|H| <= c``. Then
      ``|H~| <= 2c`` and ``Lip(f) <= sup|d| Lip(H~) + Lip(d) sup|H~| <= c (1 + 2 * 1/2) = 2c``
      (``c`` on R^n). The scale is chosen from the step size as ``c = kappa / (h * 2)``
      (``kappa / h`` on R^n; 2.5 and 5 with the defaults), i.e. **h * Lip(f) <= kappa < 1**: every Euler step
      ``y -> y + h f(y)`` is a bi-Lipschitz homeomorphism with singular values of its Jacobian
      in ``[1 - kappa, 1 + kappa]`` (so ``det J_F > 0``), and the discrete ``F`` is a
      diffeomorphism by construction, for any parameters. For RK4 the increment is
      ``(e^{h L} - 1)``-Lipschitz, so ``kappa < ln 2`` is required (the default 0.5 fits both).
      Because ``f`` vanishes on the boundary ``theta = pi`` and a step moves a point less than
      its distance to the boundary, the ball ``theta <= pi`` is invariant.
      ``lipschitz=False`` (thesis): plain MLP, no bound, invertibility not guaranteed.

    Latent field ``g(y) = -s(y) * y / sqrt(|y|^2 + rho^2)``. ``rho`` smooths the thesis'
    ``-y/|y|`` at ``y = 0``: with the default ``rho = 1`` the latent field is ``~ -s y`` (like the
    linear field, exponential convergence) for ``|y| << 1`` and has speed ``~ s`` (bounded) far
    away; ``rho -> 0`` recovers the unit-direction field (``rho = 0`` is allowed, ``g(0) = 0``).
    Near the goal the pulled-back field is ``~ -(s/rho) x`` whatever ``F`` is (a conjugate of
    ``-s I`` is ``-s I``), so no MSVF can spiral right at the goal. Speed
    ``speed="exp_tanh"`` (this constructor's default): ``s = exp(tanh(S(y)))`` in ``[1/e, e]``,
    bounded away from 0 so regression cannot collapse it; ``speed="softplus"`` (thesis; with
    ``center="penalty"`` and ``lipschitz=False`` the training default of
    conf/policy/msvf_residual.yaml since #23's ablation) is unbounded below;
    ``speed="min_softplus"``: ``s = s_min + softplus(S(y) + b)`` with ``b`` chosen so that
    ``s = 1`` at ``S = 0``: bounded below by ``s_min`` (default 1/e, as ``exp_tanh``) but with
    no upper cap, so a gain PPO wants is a gain it can reach (``exp_tanh`` saturates at e).
    Along a trajectory of the field, ``d|F(x)|/dt = -s |y| / sqrt(|y|^2 + rho^2) < 0``.

    ``latent_gain="diagonal"``: ``g(y) = -s(y) * (a * y) / sqrt(|y|^2 + rho^2)`` with a learned
    per-coordinate gain ``a_i = a_min + (1 - a_min) exp(p_i)`` (``a = 1`` at ``p = 0``, so it
    starts as the isotropic field; log-scale, so a regression reaches ratios of 30 in a few
    thousand Adam steps). Still stable for any parameters: ``d|y|^2/dt = -2 s sum_i a_i y_i^2
    / sqrt(|y|^2 + rho^2) < 0`` (``a_i >= a_min > 0``), the ball ``theta <= pi`` stays invariant,
    and the linearisation at the goal is ``-(s/rho) J^-1 diag(a) J``: convergence rates that
    differ by direction. That is what an insertion needs and the isotropic field cannot give
    (every MSVF of the isotropic kind approaches the goal along straight lines from all
    directions; a lateral rate 30x the axial one funnels the object onto the insertion axis
    first: the fixed field ``-diag(0.5, 30, 30) x`` alone inserts on Box2D, ``-x`` does not,
    docs/results.md "Priors from demonstrations").

    Jacobian ``J_F`` is propagated in forward mode alongside the solver steps
    (``J <- J + h J_f(y) J`` for Euler) through the MLP's layers, as matmuls folded over the batch
    (not autograd.functional / jacfwd); it is differentiable with ordinary autograd. Pullback:
    ``J_F z = g`` by ``torch.linalg.solve`` (``pullback_solver="lu"``, default) or by
    :func:`solve_unrolled` (``"unrolled"``: plain tensor ops, for torch.export and ONNX). Guard:
    rows whose ``det J_F <= 0`` or whose condition-number bound
    ``2 (|J|_F^2 / n)^{n/2} / |det J|`` (Guggenheimer-Edelman-Johnson, an upper bound on the
    2-norm condition number, costs one LU) exceeds ``cond_max`` are solved by damped least
    squares ``(J^T J + lam^2 I) z = J^T g`` with ``lam = damping * |J|_F / sqrt(n)``;
    ``fallback_count`` counts those rows (0 in practice with ``lipschitz=True``).
    """

    def __init__(
        self,
        manifold: str = "R3xSO3",
        hidden: Sequence[int] = (32, 32),
        steps: int = 10,
        solver: str = "euler",
        *,
        rho: float = 1.0,
        speed: str = "exp_tanh",
        center: str = "construction",
        lipschitz: bool = True,
        kappa: float = 0.5,
        speed_hidden: Sequence[int] | None = None,
        s_min: float = math.exp(-1.0),
        latent_gain: str = "isotropic",
        a_min: float = 0.01,
        negative_slope: float = 0.01,
        goal_pose: torch.Tensor | None = None,
        fix_center_w: float = 1.5,
        fix_center_v: float = 0.1,
        fix_center_alpha: float = 1e-5,
        cond_max: float = 1e6,
        damping: float = 1e-3,
        pullback_solver: str = "lu",
    ) -> None:
        super().__init__()
        self.manifold = manifold
        self.dim = n = _check_manifold(manifold)
        _check_goal_pose(goal_pose, manifold)
        if pullback_solver not in PULLBACK_SOLVERS:
            raise ValueError(f"unknown pullback_solver {pullback_solver!r}; valid: {list(PULLBACK_SOLVERS)}")
        self.pullback_solver = pullback_solver
        # Set by bake_weights(): the layers then hold W / max(1, sigma_max(W)) themselves.
        self.weights_baked = False
        if solver not in _SOLVERS:
            raise ValueError(f"unknown solver {solver!r}; valid: {sorted(_SOLVERS)}")
        if speed not in _SPEEDS:
            raise ValueError(f"unknown speed {speed!r}; valid: {list(_SPEEDS)}")
        if latent_gain not in _LATENT_GAINS:
            raise ValueError(f"unknown latent_gain {latent_gain!r}; valid: {list(_LATENT_GAINS)}")
        if not 0.0 < a_min < 1.0:
            raise ValueError(f"a_min must be in (0, 1) (the gain at p = 0 is 1), got {a_min}")
        if center not in _CENTERS:
            raise ValueError(f"unknown center {center!r}; valid: {list(_CENTERS)}")
        if len(hidden) < 1:
            raise ValueError("hidden needs at least one layer width")
        if int(steps) < 1:
            raise ValueError(f"steps must be >= 1, got {steps}")
        if lipschitz and not 0.0 < kappa < _KAPPA_LIMIT[solver]:
            raise ValueError(
                f"kappa must be in (0, {_KAPPA_LIMIT[solver]:.4f}) for solver {solver!r}, got {kappa}"
            )
        if rho < 0:
            raise ValueError(f"rho must be >= 0, got {rho}")
        if not 0.0 < s_min < 1.0:
            raise ValueError(f"s_min must be in (0, 1) (the speed at S(y) = 0 is 1), got {s_min}")
        self.s_min = float(s_min)
        # softplus(b) = 1 - s_min, so that s = 1 at S(y) = 0 as for the other parameterisations.
        self._s_shift = math.log(math.expm1(1.0 - self.s_min))
        self.steps, self.solver, self.rho = int(steps), solver, float(rho)
        self.speed, self.center, self.lipschitz, self.kappa = speed, center, lipschitz, kappa
        self.negative_slope = float(negative_slope)
        self.goal_pose = goal_pose
        self.fix_center_w, self.fix_center_v = fix_center_w, fix_center_v
        self.fix_center_alpha = fix_center_alpha
        self.log_cond_max, self.damping = math.log(cond_max), damping
        self.rotation = ROTATION_SLICE[manifold]
        lip_factor = 1.0 if self.rotation is None else 2.0
        self.h_scale = kappa * self.steps / lip_factor if lipschitz else None
        self.fallback_count = 0

        widths = [n + 1, *hidden, n]  # H reads (y, t)
        self.h_layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:]))
        s_layers: list[nn.Module] = []
        width = n
        for w in speed_hidden if speed_hidden is not None else hidden:
            s_layers += [nn.Linear(width, w), nn.LeakyReLU(self.negative_slope)]
            width = w
        s_layers.append(nn.Linear(width, 1))
        self.speed_net = nn.Sequential(*s_layers)
        # Only a diagonal gain has the parameter, so isotropic checkpoints keep their state_dict.
        self.latent_gain, self.a_min = latent_gain, float(a_min)
        if latent_gain == "diagonal":
            self.gain_raw = nn.Parameter(torch.zeros(n))

    # --- diffeomorphism -------------------------------------------------------------------

    def _weights(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        out = []
        for layer in self.h_layers:
            w = layer.weight
            if self.lipschitz and not self.weights_baked:
                w = w / torch.linalg.matrix_norm(w, 2).clamp_min(1.0)
            out.append((w, layer.bias))
        return out

    @torch.no_grad()
    def bake_weights(self) -> MSVFNominal:
        """For inference and export only: write the spectrally normalised weights
        ``W / max(1, sigma_max(W))`` into the layers once, so a call evaluates no SVD (ONNX has
        no op for it). In place (use a copy: the baked module must not be trained or saved as
        a training checkpoint, its weights are no longer the raw parameters). Returns self."""
        if not self.weights_baked:
            for layer, (w, _) in zip(self.h_layers, self._weights()):
                layer.weight.copy_(w)
            self.weights_baked = True
        return self

    def _layers(self, weights):
        """``(W_y^T, b, w_t)`` per layer, sliced and transposed once per call rather than per
        solver stage: ``w_t`` is the first layer's time column (None for the others)."""
        n = self.dim
        (w0, b0), *rest = weights
        return [(w0[:, :n].T, b0, w0[:, n])] + [(w.T, b, None) for w, b in rest]

    def _H(self, y, t, layers, tangent=None):
        """H(y, t) and, given ``tangent`` T (B, m, n) whose rows are directions in y-space,
        the directional derivatives ``(J_H T^T)^T`` (B, m, n). ``t`` broadcasts against (B, 1).
        ``layers``: :meth:`_layers`.

        Tangents are kept row-wise so every layer is one folded matmul (B*m, k) @ (k, k')
        instead of a batched matmul per sample.
        """
        *body, (wl_t, bl, _) = layers
        a, da = y, tangent
        for w_t, b, w_time in body:
            z = a @ w_t + b
            if w_time is not None:
                z = z + t * w_time
            if da is not None:
                slope = (z > 0).to(z.dtype).mul_(1.0 - self.negative_slope).add_(self.negative_slope)
                da = (da @ w_t) * slope.unsqueeze(-2)
            a = torch.nn.functional.leaky_relu(z, self.negative_slope)
        u = a @ wl_t + bl
        du = da @ wl_t if da is not None else None
        if self.h_scale is None:
            return u, du
        th = torch.tanh(u)
        if du is not None:
            du = du * (self.h_scale * (1.0 - th * th)).unsqueeze(-2)
        return self.h_scale * th, du

    def _f(self, y, t, h0, weights, tangent=None):
        """f = d(y) * H~(y, t) and its directional derivatives along the rows of ``tangent``."""
        hv, dh = self._H(y, t, weights, tangent)
        if h0 is not None:
            hv = hv - h0
        if self.rotation is None:
            return hv, dh
        r = y[:, self.rotation]
        # The clamp only matters for |r| < 1e-6, where sin(theta)/theta = 1 to float precision.
        theta = (r * r).sum(-1, keepdim=True).clamp_min(1e-12).sqrt()
        d = 0.5 * (1.0 + torch.cos(theta))
        f = d * hv
        if tangent is None:
            return f, None
        grad_r = (-0.5 * torch.sin(theta) / theta) * r  # grad of d w.r.t. the rotation part
        dd = (tangent[:, :, self.rotation] * grad_r.unsqueeze(-2)).sum(-1, keepdim=True)
        return f, d.unsqueeze(-1) * dh + dd * hv.unsqueeze(-2)

    def flow(self, x: torch.Tensor, jacobian: bool = False):
        """F(x) for x of shape (B, n), optionally with J_F (B, n, n). No input validation (usable
        under torch.func transforms); prefer :meth:`diffeo`."""
        c, b = _SOLVERS[self.solver]
        h = 1.0 / self.steps
        weights = self._layers(self._weights())
        times = (
            torch.arange(self.steps, dtype=x.dtype, device=x.device).unsqueeze(-1)
            + torch.tensor(c, dtype=x.dtype, device=x.device)
        ).reshape(-1, 1) * h
        h0 = None
        if self.center == "construction":
            # H(0, t) for every stage time at once; y = 0 is then a fixed point of each step.
            zeros = torch.zeros(times.shape[0], self.dim, dtype=x.dtype, device=x.device)
            h0 = self._H(zeros, times, weights)[0]
        y = x
        # jt = J_F^T: row j is dF/dx_j, propagated with the state (forward mode).
        jt = None
        if jacobian:
            jt = torch.eye(self.dim, dtype=x.dtype, device=x.device).expand(x.shape[0], -1, -1)
        stage = 0
        for _ in range(self.steps):
            dy = djt = k = dk = None
            for ci, bi in zip(c, b):
                ys = y if k is None else torch.add(y, k, alpha=h * ci)
                ts = jt if dk is None else torch.add(jt, dk, alpha=h * ci)
                k, dk = self._f(ys, times[stage], None if h0 is None else h0[stage], weights, ts)
                dy = (k if bi == 1.0 else bi * k) if dy is None else torch.add(dy, k, alpha=bi)
                if jacobian:
                    djt = (dk if bi == 1.0 else bi * dk) if djt is None else torch.add(djt, dk, alpha=bi)
                stage += 1
            y = torch.add(y, dy, alpha=h)
            if jacobian:
                jt = torch.add(jt, djt, alpha=h)
        return (y, jt.transpose(-1, -2)) if jacobian else y

    def _batch(self, x_hat: torch.Tensor, what: str, validate: bool = True) -> torch.Tensor:
        # (an attribute, not next(self.parameters()): losses that call the module with swapped-in
        # plain tensors, TD3Loss' target networks, leave it no parameters)
        check_features(x_hat, self.dim, f"MSVFNominal({self.manifold}) {what}", validate,
                       dtype=self.h_layers[0].weight.dtype)
        return x_hat.reshape(-1, self.dim)

    def diffeo(self, x_hat: torch.Tensor, jacobian: bool = False):
        """F(x_hat) of shape (..., n), and J_F (..., n, n) if ``jacobian``."""
        lead = x_hat.shape[:-1]
        out = self.flow(self._batch(x_hat, "x_hat"), jacobian)
        if jacobian:
            y, jac = out
            return y.reshape(*lead, self.dim), jac.reshape(*lead, self.dim, self.dim)
        return out.reshape(*lead, self.dim)

    # --- latent field and pullback --------------------------------------------------------

    def latent_speed(self, y: torch.Tensor) -> torch.Tensor:
        """``s(y)`` (..., 1) of the latent field (see the class docstring)."""
        raw = self.speed_net(y)
        if self.speed == "exp_tanh":
            return torch.exp(torch.tanh(raw))
        if self.speed == "min_softplus":
            return self.s_min + nn.functional.softplus(raw + self._s_shift)
        return nn.functional.softplus(raw)

    def latent_gains(self) -> torch.Tensor | None:
        """The per-coordinate gains ``a`` (n,) of ``latent_gain="diagonal"``, else None."""
        if self.latent_gain != "diagonal":
            return None
        return self.a_min + (1.0 - self.a_min) * torch.exp(self.gain_raw)

    def latent_field(self, y: torch.Tensor) -> torch.Tensor:
        s = self.latent_speed(y)
        norm = ((y * y).sum(-1, keepdim=True) + self.rho**2).sqrt().clamp_min(1e-12)
        a = self.latent_gains()
        return -s * (y if a is None else a * y) / norm

    def _guard(self, jac, sign, logabsdet):
        """Rows to solve by damped least squares (see the class docstring)."""
        n = self.dim
        fro2 = (jac * jac).sum((-2, -1))
        log_cond = math.log(2.0) + 0.5 * n * torch.log(fro2 / n) - logabsdet
        return (sign <= 0) | ~(log_cond <= self.log_cond_max), fro2

    def _damped_system(self, jac, g, fro2):
        """``(J^T J + lam^2 I, J^T g)`` with ``lam = damping |J|_F / sqrt(n)``."""
        n = self.dim
        eye = torch.eye(n, dtype=jac.dtype, device=jac.device)
        jt = jac.transpose(-1, -2)
        lam2 = (self.damping**2) * fro2 / n
        return jt @ jac + lam2[..., None, None] * eye, (jt @ g.unsqueeze(-1)).squeeze(-1)

    def _pullback(self, jac: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        """Solve ``J_F z = g`` row-wise, guarded (class docstring). Eager with the "lu" solver:
        the fallback runs only when a row needs it and ``fallback_count`` counts such rows.
        Under vmap/compile/export, or with ``pullback_solver="unrolled"``, both solutions are
        computed for every row and ``torch.where`` picks one (no data-dependent branch, same
        values; ``fallback_count`` is not updated there). "unrolled" is for inference: a
        singular row's non-finite exact solution sits in the branch ``where`` drops, harmless
        forward but a NaN gradient backward (the "lu" path swaps such rows for I first)."""
        n = self.dim
        if self.pullback_solver == "unrolled":
            # One elimination for both systems (stacked on the batch dimension): the damped
            # system only depends on J, not on the exact solve.
            fro2 = (jac * jac).sum((-2, -1))
            a_d, b_d = self._damped_system(jac, g, fro2)
            z, sign, logabsdet = solve_unrolled(torch.cat([jac, a_d]), torch.cat([g, b_d]))
            b = jac.shape[0]  # slices, not split(b): split guards the chunk count on the batch size
            bad, _ = self._guard(jac, sign[:b], logabsdet[:b])
            return torch.where(bad[:, None], z[b:], z[:b])
        eye = torch.eye(n, dtype=jac.dtype, device=jac.device)
        with torch.no_grad():
            sign, logabsdet = torch.linalg.slogdet(jac)
            bad, fro2 = self._guard(jac, sign, logabsdet)
        if is_traced(jac, g):
            # Bad rows get the identity here so the exact solve (and its backward) stays finite.
            z = torch.linalg.solve(torch.where(bad[:, None, None], eye, jac), g)
            a_d, b_d = self._damped_system(jac, g, (jac * jac).sum((-2, -1)))
            return torch.where(bad[:, None], torch.linalg.solve(a_d, b_d), z)
        if not bool(bad.any()):
            return torch.linalg.solve(jac, g)
        z = torch.linalg.solve(torch.where(bad[:, None, None], eye, jac), g)
        jb, gb = jac[bad], g[bad]
        a_d, b_d = self._damped_system(jb, gb, (jb * jb).sum((-2, -1)))
        zb = torch.linalg.solve(a_d, b_d)
        self.fallback_count += int(bad.sum())
        return z.index_put((bad.nonzero().squeeze(-1),), zb)

    def field(self, x_hat: torch.Tensor, return_latent: bool = False, *, validate: bool = True):
        """Velocity in goal-frame tangent coordinates (before the adjoint), shape (..., n);
        with ``return_latent`` also ``F(x_hat)``, which the evaluation already computed.
        ``validate=False`` skips the NaN/inf check of ``x_hat`` (see :meth:`forward`)."""
        x = self._batch(x_hat, "x_hat", validate)
        y, jac = self.flow(x, jacobian=True)
        z = self._pullback(jac, self.latent_field(y)).reshape(x_hat.shape)
        return (z, y.reshape(x_hat.shape)) if return_latent else z

    def forward(self, x_hat: torch.Tensor, *, validate: bool = True) -> torch.Tensor:
        """World-frame command. ``x_hat`` is checked for NaN/inf here, at the boundary, in
        eager calls with ``validate=True``; nothing below branches on data, so the module runs
        under torch.vmap, torch.compile(fullgraph=True) and torch.export."""
        return _to_world(x_hat, self.field(x_hat, validate=validate), self.manifold, self.goal_pose)

    def fix_center_loss(self) -> torch.Tensor:
        """``w |F(x_H)|^2 + v log(|F(x_H)|^2 + alpha)`` at the goal ``x_H = 0`` (thesis 4.2.2).

        With ``center="construction"`` F(0) = 0, so this is the constant ``v log(alpha)`` with
        zero gradient; adding it to the loss is harmless.
        """
        p = self.h_layers[0].weight
        y0 = self.flow(torch.zeros(1, self.dim, dtype=p.dtype, device=p.device))
        n2 = (y0 * y0).sum()
        return self.fix_center_w * n2 + self.fix_center_v * torch.log(n2 + self.fix_center_alpha)


# The keyword options of MSVFNominal a config may set (policy.msvf.<option>): all but the
# manifold and the goal pose, which the task decides.
MSVF_OPTIONS: tuple[str, ...] = tuple(
    p for p in inspect.signature(MSVFNominal.__init__).parameters if p not in ("self", "manifold", "goal_pose"))


def msvf_defaults() -> dict:
    """MSVFNominal's default of every option of ``MSVF_OPTIONS`` (what ``policy.msvf: {}`` builds)."""
    params = inspect.signature(MSVFNominal.__init__).parameters
    return {name: params[name].default for name in MSVF_OPTIONS}


def msvf_from_options(options, manifold: str = "R3xSO3", key: str = "policy.msvf") -> MSVFNominal:
    """The ``MSVFNominal`` of ``options`` (a mapping of ``MSVF_OPTIONS``) on ``manifold``, or a
    ``ValueError`` naming the first bad option: an unknown name (with the closest spelling and
    the valid names) or a value the constructor refuses (``steps=0``, ``speed=fast``, a kappa out
    of range). A config check builds one and drops it, so a config fails when it is checked, not
    when the actor is built; ``pretrain`` fits the one it gets."""
    from msvf_rl.registry import did_you_mean

    for name in options:
        if name not in MSVF_OPTIONS:
            raise ValueError(f"{key}.{name} is not an MSVF option{did_you_mean(name, MSVF_OPTIONS)}; "
                             f"valid: {', '.join(MSVF_OPTIONS)}")
    try:
        return MSVFNominal(manifold, **dict(options))
    except (TypeError, ValueError) as exc:
        given = ", ".join(f"{k}={v!r}" for k, v in options.items())
        raise ValueError(f"{key} ({given}): {exc}") from None
