"""MSVFNominal / LinearNominal: Jacobian, boundary, centre, stability, expressiveness, errors."""

from __future__ import annotations

import math

import pytest
import torch

from msvf_rl.geometry import TANGENT_DIM
from msvf_rl.modules import LinearNominal, MSVFNominal

MANIFOLDS = ["R2", "R2xSO2", "R3", "R3xSO3"]
ROT_MANIFOLDS = ["R2xSO2", "R3xSO3"]


def sample_tangent(manifold: str, count: int, pos_scale: float = 1.0, max_angle: float = math.pi,
                   generator: torch.Generator | None = None, dtype=torch.float32) -> torch.Tensor:
    """Positions uniform in [-pos_scale, pos_scale]^n, rotation angle uniform in [0, max_angle)
    (random axis for SO(3), random sign for SO(2)); the first 10 rows sit at max_angle."""
    n = TANGENT_DIM[manifold]
    n_pos = {"R2": 2, "R2xSO2": 2, "R3": 3, "R3xSO3": 3}[manifold]
    kw = dict(generator=generator, dtype=dtype)
    pos = (torch.rand(count, n_pos, **kw) * 2 - 1) * pos_scale
    if n == n_pos:
        return pos
    axis = torch.randn(count, n - n_pos, **kw)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    angle = torch.rand(count, 1, **kw) * max_angle
    angle[:10] = max_angle
    return torch.cat([pos, axis * angle], dim=-1)


def set_rotation_angle(x: torch.Tensor, manifold: str, angle: float) -> torch.Tensor:
    rot = slice({"R2xSO2": 2, "R3xSO3": 3}[manifold], None)
    x = x.clone()
    r = x[:, rot]
    x[:, rot] = r / r.norm(dim=-1, keepdim=True) * angle
    return x


# --- Jacobian, boundary, centre -------------------------------------------------------------

@pytest.mark.parametrize("solver", ["euler", "rk4"])
@pytest.mark.parametrize("manifold", MANIFOLDS)
def test_jacobian_matches_finite_differences(manifold, solver):
    torch.manual_seed(1)
    m = MSVFNominal(manifold, solver=solver).double()
    x = sample_tangent(manifold, 16, pos_scale=2.0, max_angle=math.pi - 0.05, dtype=torch.float64)
    _, jac = m.diffeo(x, jacobian=True)
    eps = 1e-6
    n = m.dim
    cols = []
    for j in range(n):
        e = torch.zeros(n, dtype=torch.float64)
        e[j] = eps
        cols.append((m.diffeo(x + e) - m.diffeo(x - e)) / (2 * eps))
    jac_fd = torch.stack(cols, dim=-1)
    rel = ((jac - jac_fd).norm(dim=(-2, -1)) / jac_fd.norm(dim=(-2, -1))).max().item()
    assert rel <= 1e-4, rel


@pytest.mark.parametrize("manifold", ROT_MANIFOLDS)
def test_identity_at_boundary_and_finite_at_antipode(manifold):
    torch.manual_seed(2)
    m = MSVFNominal(manifold)
    x = set_rotation_angle(sample_tangent(manifold, 64, pos_scale=3.0), manifold, math.pi)
    y, jac = m.diffeo(x, jacobian=True)
    torch.testing.assert_close(y, x, atol=1e-6, rtol=0)
    assert torch.isfinite(jac).all()
    # exactly antipodal, axis-aligned, at the goal position, and just inside the boundary
    antipode = torch.zeros(3, m.dim)
    antipode[:, -1] = math.pi
    antipode[1, -1] = -math.pi
    antipode[2, -1] = math.pi - 1e-6
    x_all = torch.cat([x, antipode]).requires_grad_(True)
    out = m(x_all)
    assert torch.isfinite(out).all()
    out.sum().backward()
    assert torch.isfinite(x_all.grad).all()
    assert all(torch.isfinite(p.grad).all() for p in m.parameters() if p.grad is not None)
    assert m.fallback_count == 0


def test_center_fixed_by_construction_throughout_training():
    torch.manual_seed(3)
    m = MSVFNominal("R3xSO3")
    opt = torch.optim.Adam(m.parameters(), lr=1e-2)
    zero = torch.zeros(1, 6)
    for _ in range(50):
        # push F(0) away from 0 as hard as possible: by construction it cannot move
        loss = (m.diffeo(zero) - 1.0).square().sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert m.diffeo(zero).abs().max().item() <= 1e-6
    expected = 0.1 * math.log(1e-5)
    assert m.fix_center_loss().item() == pytest.approx(expected, abs=1e-6)
    # the field vanishes at the goal
    assert m.field(zero).abs().max().item() <= 1e-6


@pytest.mark.slow
def test_penalty_option_fix_center_loss_reaches_center():
    torch.manual_seed(4)
    m = MSVFNominal("R2xSO2", center="penalty")
    zero = torch.zeros(1, 3)
    start = m.diffeo(zero).norm().item()
    assert start > 1e-3  # not fixed by construction
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    # annealed: a constant Adam step keeps jittering F(0) at ~lr around the centre
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, 300)
    for _ in range(300):
        x = sample_tangent("R2xSO2", 64)
        loss = (m.field(x) + x).square().mean() + m.fix_center_loss()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    end = m.diffeo(zero).norm().item()
    assert end <= 1e-3, (start, end)


def test_invertibility_guaranteed_for_any_weights():
    """With lipschitz=True every Euler step's Jacobian has singular values in
    [1 - kappa, 1 + kappa], so J_F's lie in [(1-kappa)^N, (1+kappa)^N] whatever the weights."""
    torch.manual_seed(5)
    m = MSVFNominal("R3xSO3").double()
    with torch.no_grad():
        for p in m.parameters():
            p.mul_(50.0)  # adversarially large weights and biases
    x = sample_tangent("R3xSO3", 256, pos_scale=5.0, dtype=torch.float64)
    _, jac = m.diffeo(x, jacobian=True)
    sv = torch.linalg.svdvals(jac)
    lo, hi = (1 - m.kappa) ** m.steps, (1 + m.kappa) ** m.steps
    assert sv.min().item() >= lo * (1 - 1e-9) and sv.max().item() <= hi * (1 + 1e-9)
    assert (torch.linalg.det(jac) > 0).all()


def test_pullback_guard_falls_back_on_singular_jacobian():
    m = MSVFNominal("R2")
    jac = torch.stack([torch.eye(2), torch.tensor([[1.0, 1.0], [1.0, 1.0]]), torch.diag(torch.tensor([1.0, -1.0]))])
    jac.requires_grad_(True)
    g = torch.ones(3, 2)
    z = m._pullback(jac, g)
    assert m.fallback_count == 2
    torch.testing.assert_close(z[0], g[0])
    assert torch.isfinite(z).all()
    z.sum().backward()
    assert torch.isfinite(jac.grad).all()


@pytest.mark.slow
def test_speed_bounded_where_softplus_collapses():
    """Regressing the field onto 0 drives the thesis softplus speed towards 0; the default
    exp(tanh(.)) speed cannot leave [1/e, e]."""
    speeds = {}
    for speed in ("exp_tanh", "softplus"):
        torch.manual_seed(6)
        m = MSVFNominal("R2", speed=speed)
        opt = torch.optim.Adam(m.parameters(), lr=1e-2)
        for _ in range(200):
            x = sample_tangent("R2", 64)
            loss = m.field(x).square().mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            x = sample_tangent("R2", 512, pos_scale=3.0)
            y = m.diffeo(x)
            g = m.latent_field(y)
            s = g.norm(dim=-1) * ((y * y).sum(-1) + m.rho**2).sqrt() / y.norm(dim=-1)
        speeds[speed] = s.min().item()
    assert speeds["exp_tanh"] >= math.exp(-1) * (1 - 1e-5)
    assert speeds["softplus"] < 0.05, speeds


@pytest.mark.slow
def test_min_softplus_speed_has_a_floor_but_no_cap():
    """Regressing onto a field 10x faster than the linear one drives min_softplus past the
    exp_tanh cap e; regressing onto 0 leaves it at its floor s_min, never below."""
    for target_gain, check in ((10.0, lambda s: s.max() > 2 * math.e), (0.0, lambda s: s.min() >= m.s_min)):
        torch.manual_seed(3)
        m = MSVFNominal("R2xSO2", speed="min_softplus")
        opt = torch.optim.Adam(m.parameters(), lr=1e-2)
        for _ in range(300):
            x = sample_tangent("R2xSO2", 64)
            loss = (m.field(x) + target_gain * x).square().mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            s = m.latent_speed(m.diffeo(sample_tangent("R2xSO2", 512)))
        assert check(s), (target_gain, s.min().item(), s.max().item())
        assert s.min() >= m.s_min * (1 - 1e-6)
    with pytest.raises(ValueError, match="s_min"):
        MSVFNominal("R2", speed="min_softplus", s_min=1.5)


# --- stability ---------------------------------------------------------------------------------

def convergence_time_bound(m: MSVFNominal, y0_max: float, tol: float) -> float:
    """Time by which every trajectory of the exact field is within ``tol`` of the goal.

    Along a trajectory y = F(x) obeys y_dot = g(y), so d|y|/dt = -s |y| / sqrt(|y|^2 + rho^2)
    <= -s_min |y| / sqrt(|y|^2 + rho^2) (s_min = 1/e by default, for exp_tanh and min_softplus). Integrating, |y| reaches eps by
    T = (Phi(|y0|) - Phi(eps)) / s_min, Phi(u) = sqrt(u^2 + rho^2) - rho ln((rho + sqrt(u^2 + rho^2)) / u).
    |x| <= Lip(F^-1) |y| with Lip(F^-1) <= (1 - kappa)^-steps (Euler, F(0) = 0), so
    eps = tol * (1 - kappa)^steps guarantees |x| <= tol.
    """
    rho, s_min = m.rho, m.s_min  # both speed options are bounded below by s_min
    a = m.latent_gains()
    if a is not None:  # diagonal gain: d|y|/dt <= -s_min min(a) |y| / sqrt(|y|^2 + rho^2)
        s_min = s_min * a.min().item()
    eps = tol * (1 - m.kappa) ** m.steps

    def phi(u):
        r = math.sqrt(u * u + rho * rho)
        return r - rho * math.log((rho + r) / u)

    return (phi(y0_max) - phi(eps)) / s_min


@torch.no_grad()
def integrate_until_goal(m: MSVFNominal, x: torch.Tensor, tol: float = 1e-3, eta: float = 0.1,
                         dt_max: float = 0.5, max_iter: int = 3000):
    """Explicit Euler on x_dot = field(x) with a per-trajectory step dt = min(dt_max, eta |x| / |v|)
    (each step moves a trajectory by at most 10 % of its distance to the goal; the field itself is
    never clamped). Returns the time each trajectory first gets within ``tol`` (NaN if never)
    and the largest cosine, over every visited point, between F(x) and the latent velocity
    J_F(x) field(x) = d F(x(t)) / dt (one forward-mode JVP of the flow). |F| decreases along
    the exact trajectories iff that cosine is negative; the pullback makes it -1 (the latent
    field is -s y / sqrt(|y|^2 + rho^2)) up to the float32 solve's error, which grows with the
    Jacobian's condition number (cosines of -0.99x are measured after regression). The discrete Euler steps themselves may raise |F| by their own
    truncation error, which says nothing about the field."""
    reach = torch.full((x.shape[0],), float("nan"))
    idx = torch.arange(x.shape[0])
    t = torch.zeros(x.shape[0])

    def descent_cosine(x, v, y):
        _, ydot = torch.func.jvp(m.flow, (x,), (v,))
        return ((y * ydot).sum(-1) / (y.norm(dim=-1) * ydot.norm(dim=-1)).clamp_min(1e-30)).max().item()

    v, y = m.field(x, return_latent=True)
    worst_cos = descent_cosine(x, v, y)
    for _ in range(max_iter):
        dt = torch.clamp(eta * x.norm(dim=-1) / v.norm(dim=-1).clamp_min(1e-12), max=dt_max)
        x = x + dt[:, None] * v
        t = t + dt
        v, y = m.field(x, return_latent=True)
        worst_cos = max(worst_cos, descent_cosine(x, v, y))
        done = x.norm(dim=-1) < tol
        reach[idx[done]] = t[done]
        keep = ~done
        idx, x, v, t = idx[keep], x[keep], v[keep], t[keep]
        if idx.numel() == 0:
            break
    return reach, worst_cos


@pytest.mark.slow
@pytest.mark.timeout(1800)  # 95-260 s per case measured at load 3-5; far above that
# The CI budget (each init costs ~40 s quiet: two phases, 1,000 starts): 2 inits on the harder
# manifold for both speeds, 1 on R2xSO2 (5 inits per case once, then 3, then 2).
# The diagonal latent gain: 1 init on the harder manifold.
@pytest.mark.parametrize("manifold,speed,inits,gain", [("R2xSO2", "exp_tanh", 1, "isotropic"),
                                                       ("R3xSO3", "exp_tanh", 2, "isotropic"),
                                                       ("R3xSO3", "min_softplus", 2, "isotropic"),
                                                       ("R3xSO3", "min_softplus", 1, "diagonal")])
def test_stability_random_inits_and_after_regression(manifold, speed, inits, gain):
    """Random inits (``inits``), each checked at init and after 500 Adam steps (lr 1e-2) regressing the
    field (+ fix-center loss) onto a random non-stable target field on the training region
    (positions in [-1, 1]^n, any rotation): 1,000 starts on 10x the training region in position
    and rotation angles up to pi - 0.01 all reach the goal within the time bound, with
    d|F(x(t))|/dt < 0 at every point visited (cosine of F and its velocity <= -0.9; with a
    diagonal gain ``a`` the exact cosine of ``y`` and ``-a * y`` is only bounded by Kantorovich's
    ``-2 sqrt(min a max a) / (min a + max a)``, so 0.9 of that)."""
    tol = 1e-3
    gen = torch.Generator().manual_seed(7)
    starts = sample_tangent(manifold, 1000, pos_scale=10.0, max_angle=math.pi - 0.01, generator=gen)
    n = TANGENT_DIM[manifold]
    for seed in range(inits):
        torch.manual_seed(100 + seed)
        m = MSVFNominal(manifold, speed=speed, latent_gain=gain)
        target_net = torch.nn.Sequential(torch.nn.Linear(n, 32), torch.nn.Tanh(), torch.nn.Linear(32, n))
        for phase in ("init", "trained"):
            if phase == "trained":
                opt = torch.optim.Adam(m.parameters(), lr=1e-2)
                for _ in range(500):
                    x = sample_tangent(manifold, 32)
                    with torch.no_grad():
                        target = 2.0 * target_net(x)
                    loss = (m.field(x) - target).square().mean() + m.fix_center_loss()
                    opt.zero_grad()
                    loss.backward()
                    opt.step()
            with torch.no_grad():
                y0_max = m.diffeo(starts).norm(dim=-1).max().item()
            bound = convergence_time_bound(m, y0_max, tol)
            reach, worst_cos = integrate_until_goal(m, starts, tol, max_iter=3000 if gain == "isotropic" else 20000)
            label = f"{manifold} {speed} {gain} seed {seed} {phase}"
            cos_max = -0.9
            if (a := m.latent_gains()) is not None:
                lo, hi = a.min().item(), a.max().item()
                cos_max = -0.9 * 2 * math.sqrt(lo * hi) / (lo + hi)
                label += f" (gains {lo:.3g}..{hi:.3g})"
            assert not reach.isnan().any(), f"{label}: {int(reach.isnan().sum())} trajectories did not converge"
            assert reach.max().item() <= bound, f"{label}: reach {reach.max().item():.1f} > bound {bound:.1f}"
            assert worst_cos <= cos_max, f"{label}: d|F|/dt not clearly negative everywhere (cosine {worst_cos:.4f})"
            assert m.fallback_count == 0
            print(f"{label}: max reach time {reach.max().item():.1f} <= bound {bound:.1f}, "
                  f"max |F(x0)| {y0_max:.1f}, worst descent cosine {worst_cos:.6f}")


# --- expressiveness ------------------------------------------------------------------------

@pytest.mark.slow
def test_expressiveness_spiral():
    """A 45-degree stable spiral x_dot = -A x, A = [[1, -1], [1, 1]] / sqrt(2): the linear
    nominal's cosine similarity is cos(45 deg) = 0.707 everywhere; the fitted MSVF >= 0.95."""
    torch.manual_seed(8)
    a = torch.tensor([[1.0, -1.0], [1.0, 1.0]]) / math.sqrt(2.0)

    def target(x):
        return -(x @ a.T)

    m = MSVFNominal("R2")
    steps = 300
    opt = torch.optim.Adam(m.parameters(), lr=1e-2)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    for _ in range(steps):
        x = torch.rand(256, 2) * 2 - 1
        v, tg = m.field(x), target(x)
        loss = (v - tg).square().sum(-1).mean() - torch.nn.functional.cosine_similarity(v, tg, dim=-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    g = torch.linspace(-1, 1, 100)  # even count: the grid avoids x = 0 exactly
    grid = torch.stack(torch.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    with torch.no_grad():
        cos_msvf = torch.nn.functional.cosine_similarity(m.field(grid), target(grid), dim=-1).mean().item()
        cos_lin = torch.nn.functional.cosine_similarity(
            LinearNominal("R2").field(grid), target(grid), dim=-1).mean().item()
    print(f"spiral cosine similarity: MSVF {cos_msvf:.4f}, linear {cos_lin:.4f}")
    assert cos_msvf >= 0.95
    assert cos_lin <= 0.75
    starts = torch.rand(1000, 2) * 20 - 10
    reach, worst_cos = integrate_until_goal(m, starts)
    assert not reach.isnan().any() and worst_cos <= -0.9


# --- linear nominal, options, errors -------------------------------------------------------

@pytest.mark.parametrize("manifold", MANIFOLDS)
def test_linear_nominal_is_minus_x(manifold):
    lin = LinearNominal(manifold)
    x = sample_tangent(manifold, 32, pos_scale=2.0, max_angle=math.pi - 1e-3)
    torch.testing.assert_close(lin.field(x), -x)
    # identity goal: J_l(r) r = r, so the world command is -x_hat as well
    torch.testing.assert_close(lin(x), -x, atol=1e-5, rtol=1e-5)
    assert not list(lin.parameters())


def _identity_diffeo(m: MSVFNominal) -> MSVFNominal:
    """H constant (last layer zero), so H~ = H - H(0) = 0 and F is the identity."""
    with torch.no_grad():
        m.h_layers[-1].weight.zero_()
        m.h_layers[-1].bias.zero_()
    return m


@torch.no_grad()
def _lateral_ratio_when_axial_halves(m: MSVFNominal, x0: torch.Tensor, dt: float = 0.05) -> float:
    """Euler steps (dt * lateral rate <= 0.05 * 4 e < 1: no overshoot) until the axial error halves."""
    x = x0.clone()
    while x[0, 0] > x0[0, 0] / 2:
        x = x + dt * m.field(x)
    return (x[0, 1] / x[0, 0]).abs().item()  # lateral / axial


def test_diagonal_latent_gain_funnels_onto_the_axis_where_isotropic_cannot():
    """Any isotropic MSVF approaches the goal along straight lines near it (a conjugate of -s I
    is -s I); with F the identity its paths are straight rays. A diagonal gain with a lateral
    rate 20x the axial one closes the lateral error long before the axial one: the line-up-
    then-slide-in motion of an insertion."""
    x0 = torch.tensor([[0.3, 0.1, 0.0]])  # axial 0.3, lateral 0.1 (R2xSO2 goal frame)
    torch.manual_seed(0)
    iso = _identity_diffeo(MSVFNominal("R2xSO2"))
    diag = _identity_diffeo(MSVFNominal("R2xSO2", latent_gain="diagonal"))
    a = torch.tensor([0.2, 4.0, 4.0])
    with torch.no_grad():
        diag.gain_raw.copy_(torch.log((a - diag.a_min) / (1 - diag.a_min)))
    assert torch.allclose(diag.latent_gains(), a)
    assert _lateral_ratio_when_axial_halves(iso, x0) == pytest.approx(1 / 3, rel=1e-4)  # still on the ray
    assert _lateral_ratio_when_axial_halves(diag, x0) < 1e-4  # exact field: (1/3) 0.5**19 ~ 6e-7


def test_diagonal_latent_gain_starts_isotropic_and_isotropic_state_dicts_are_unchanged():
    torch.manual_seed(3)
    iso = MSVFNominal("R3xSO3")
    diag = MSVFNominal("R3xSO3", latent_gain="diagonal")
    assert "gain_raw" not in iso.state_dict() and iso.latent_gains() is None  # old checkpoints still load
    missing, unexpected = diag.load_state_dict(iso.state_dict(), strict=False)
    assert missing == ["gain_raw"] and not unexpected
    x = sample_tangent("R3xSO3", 64)
    assert torch.allclose(diag.field(x), iso.field(x))  # a = 1 at init
    with pytest.raises(ValueError, match="latent_gain 'full'.*valid: \\['isotropic', 'diagonal'\\]"):
        MSVFNominal("R3xSO3", latent_gain="full")
    with pytest.raises(ValueError, match="a_min"):
        MSVFNominal("R3xSO3", latent_gain="diagonal", a_min=0.0)


@pytest.mark.parametrize("kwargs", [
    dict(speed="softplus", center="penalty", lipschitz=False),
    dict(solver="rk4"),
    dict(rho=0.0),
    dict(hidden=(16,), steps=3),
    dict(latent_gain="diagonal", speed="min_softplus"),
])
def test_options_build_run_and_change_the_field(kwargs):
    """Each option changes the field of the same weights (an option silently ignored would
    not), and the field is finite and trains its diffeomorphism. The samples stay inside the
    rotation ball (``sample_tangent``'s first 10 rows sit at angle pi, where the flow is the
    identity by construction, so they would hide the diffeomorphism)."""
    torch.manual_seed(0)
    reference = MSVFNominal("R3xSO3", **{k: v for k, v in kwargs.items() if k == "hidden"})
    m = MSVFNominal("R3xSO3", **kwargs)
    missing, unexpected = m.load_state_dict(reference.state_dict(), strict=False)
    assert set(missing) <= {"gain_raw"} and not unexpected
    x = sample_tangent("R3xSO3", 42, max_angle=2.5)[10:]
    out = m(x)
    assert out.shape == (32, 6) and torch.isfinite(out).all()
    assert (out - reference(x)).abs().max() > 1e-3, f"{kwargs} leaves the field unchanged"
    out.square().sum().backward()
    assert all(layer.weight.grad.abs().sum() > 0 for layer in m.h_layers)


def test_leading_batch_dims_and_dtype():
    m = MSVFNominal("R2xSO2").double()
    x = torch.randn(4, 5, 3, dtype=torch.float64)
    assert m(x).shape == (4, 5, 3) and m(x).dtype == torch.float64
    y, jac = m.diffeo(x, jacobian=True)
    assert y.shape == (4, 5, 3) and jac.shape == (4, 5, 3, 3)
    # each row of the batch is the flat batch's row
    y_flat, jac_flat = m.diffeo(x.reshape(20, 3), jacobian=True)
    torch.testing.assert_close(y.reshape(20, 3), y_flat)
    torch.testing.assert_close(jac.reshape(20, 3, 3), jac_flat)
    torch.testing.assert_close(m(x).reshape(20, 3), m(x.reshape(20, 3)))


def test_bad_input_raises():
    m = MSVFNominal("R3xSO3")
    with pytest.raises(ValueError, match="expected 6 .* got shape \\(4, 7\\)"):
        m(torch.zeros(4, 7))
    x = torch.zeros(5, 6)
    x[1, 2] = float("nan")
    x[3, 0] = float("nan")
    with pytest.raises(ValueError, match="2 of 5 input rows contain NaN"):
        m(x)
    with pytest.raises(ValueError, match="expected 3"):
        LinearNominal("R2xSO2")(torch.zeros(2, 6))
    with pytest.raises(ValueError, match="valid"):
        MSVFNominal("SE3")
    with pytest.raises(ValueError, match="valid"):
        MSVFNominal("R2", solver="dopri5")
    with pytest.raises(ValueError, match="kappa"):
        MSVFNominal("R2", solver="rk4", kappa=0.8)
