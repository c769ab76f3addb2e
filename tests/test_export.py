"""The traceable actor (vmap over stacked parameters, torch.compile) and the exported policy
(torch.export .pt2, ONNX) loaded in a process that never imports msvf_rl."""

from __future__ import annotations

import copy
import json
import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torch.func import functional_call, stack_module_state

from msvf_rl.export import (deterministic_policy, eager_actions, export_policy, export_pt2,
                            policy_mean, random_observations, run_pt2)
from msvf_rl.modules import MSVFNominal, make_actor
from msvf_rl.modules.nominal import solve_unrolled

REPO = Path(__file__).resolve().parents[1]
BOX3D_VIC = REPO / "docs/results/runs/box3d_vic/msvf_residual/seed_0"


def _perturbed(actor, seed, scale=0.3):
    """Trained-looking weights: the residual's zero init would hide residual/gain bugs."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(scale * torch.randn(p.shape, generator=g))
    return actor


def _info(manifold, gain_dim=0):
    pose_dim, force_dim = (3, 3) if manifold in ("R2xSO2", "R2") else (7, 6)
    n = {"R2": 2, "R3": 3, "R2xSO2": 3, "R3xSO3": 6}[manifold]
    return dict(manifold=manifold, command_dim=n, gain_dim=gain_dim, pose_dim=pose_dim, force_dim=force_dim,
                command_limits=(0.1, 0.5))


def test_solve_unrolled_matches_linalg_and_flags_singular_rows():
    g = torch.Generator().manual_seed(0)
    a = torch.randn(500, 6, 6, generator=g, dtype=torch.float64)
    a[0] = 0.0  # singular: sign 0, as slogdet
    a[1, :, 2] = a[1, :, 4]
    b = torch.randn(500, 6, generator=g, dtype=torch.float64)
    x, sign, logabsdet = solve_unrolled(a, b)
    s_ref, l_ref = torch.linalg.slogdet(a[2:])
    torch.testing.assert_close(x[2:], torch.linalg.solve(a[2:], b[2:]))
    torch.testing.assert_close(sign[2:], s_ref)
    torch.testing.assert_close(logabsdet[2:], l_ref)
    assert sign[0] == 0 and sign[1] == 0


@pytest.mark.parametrize("manifold", ["R2xSO2", "R3xSO3"])
def test_unrolled_baked_nominal_matches_eager(manifold):
    torch.manual_seed(1)
    m = _perturbed(MSVFNominal(manifold), 1, 0.5)
    x = random_observations(_info(manifold), ["x_hat"], 2000)[0]
    ref = m(x)
    baked = copy.deepcopy(m).bake_weights()
    baked.pullback_solver = "unrolled"
    with torch.no_grad():
        torch.testing.assert_close(baked(x), ref.detach(), atol=1e-5, rtol=0)
    # the raw parameters are not changed by baking a copy
    assert not m.weights_baked and baked.weights_baked


def test_unrolled_pullback_guard_matches_lu_fallback():
    m = MSVFNominal("R2")
    jac = torch.stack([torch.eye(2), torch.tensor([[1.0, 1.0], [1.0, 1.0]]), torch.diag(torch.tensor([1.0, -1.0]))])
    g = torch.ones(3, 2)
    lu = m._pullback(jac, g)
    m.pullback_solver = "unrolled"
    torch.testing.assert_close(m._pullback(jac, g), lu)


@pytest.mark.parametrize("manifold,gain_dim", [("R2xSO2", 3), ("R3xSO3", 6)])
def test_vmap_over_8_parameter_sets_matches_each_model(manifold, gain_dim):
    info = _info(manifold, gain_dim)
    means = []
    for seed in range(8):
        torch.manual_seed(seed)
        actor = make_actor("msvf_residual", manifold, info["command_dim"], gain_dim, info["pose_dim"],
                           nominal_limits=(0.1, 0.5))
        means.append(policy_mean(_perturbed(actor, seed)))
    params, buffers = stack_module_state(means)
    skeleton = copy.deepcopy(means[0]).to("meta")

    def loc(p, b, x_hat, pose):
        return functional_call(skeleton, (p, b), (x_hat, pose))[0]

    x_hat, pose = random_observations(info, ["x_hat", "pose"], 32, seed=5)
    want = torch.stack([m(x_hat, pose)[0] for m in means])
    shared = torch.vmap(loc, in_dims=(0, 0, None, None))(params, buffers, x_hat, pose)
    torch.testing.assert_close(shared, want, atol=1e-6, rtol=1e-6)
    per_model = torch.vmap(loc)(params, buffers, x_hat.expand(8, -1, -1), pose.expand(8, -1, -1))
    torch.testing.assert_close(per_model, want, atol=1e-6, rtol=1e-6)
    # gradients through the ensemble reach every member's MSVF
    torch.vmap(loc, in_dims=(0, 0, None, None))(params, buffers, x_hat, pose).sum().backward()
    msvf_keys = [k for k in params if ".h_layers." in k]
    assert msvf_keys, sorted(params)
    for k in msvf_keys:
        grad = params[k].grad
        assert grad is not None, k
        assert (grad.reshape(8, -1).abs().sum(-1) > 0).all(), f"{k}: a member's MSVF got no gradient"


def test_eager_bad_input_is_still_a_clear_error():
    actor = make_actor("msvf_residual", "R3xSO3", 6, 6, residual_in_dim=7)
    x_hat, pose = random_observations(_info("R3xSO3", 6), ["x_hat", "pose"], 4)
    x_hat[1, 4] = float("inf")
    with pytest.raises(ValueError, match=r"MSVFNominal\(R3xSO3\) x_hat: 1 of 4 input rows contain NaN or inf"):
        actor(TensorDict(x_hat=x_hat, pose=pose, batch_size=[4]))
    x_hat[1, 4] = 0.0
    pose[2, 0] = float("nan")
    with pytest.raises(ValueError, match="MLPResidual pose: 1 of 4 input rows contain NaN or inf"):
        actor(TensorDict(x_hat=x_hat, pose=pose, batch_size=[4]))


@pytest.mark.slow
def test_compile_fullgraph_matches_eager():
    torch.manual_seed(0)
    actor = _perturbed(make_actor("msvf_residual", "R2xSO2", 3, 3, residual_in_dim=3,
                                  msvf_kwargs=dict(steps=2, hidden=(8,)), residual_hidden=(8,)), 0)
    mean = policy_mean(actor)
    x_hat, pose = random_observations(_info("R2xSO2", 3), ["x_hat", "pose"], 16)
    compiled = torch.compile(mean, fullgraph=True)
    torch.testing.assert_close(compiled(x_hat, pose)[0], mean(x_hat, pose)[0], atol=1e-6, rtol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("method,kw", [
    ("msvf_residual", dict(nominal_limits=(0.1, 0.5))),
    ("msvf", {}),
    ("linear_residual", {}),
    ("mlp", {}),
    ("msvf_residual", dict(residual_keys=("pose", "force_normalised"), force=True)),
])
def test_export_pt2_matches_eager_for_every_method(tmp_path, method, kw):
    kw = dict(kw)
    force = kw.pop("force", False)
    gain_dim = 0 if method == "msvf" else 6
    info = _info("R3xSO3", gain_dim)
    in_dim = info["pose_dim"] + (info["force_dim"] if force else 0)
    torch.manual_seed(2)
    actor = _perturbed(make_actor(method, "R3xSO3", 6, gain_dim, in_dim, **kw), 2)
    policy = deterministic_policy(actor, for_export=True)
    expected_keys = {"msvf": ["x_hat"], "mlp": ["pose"]}.get(method, ["x_hat", "pose"])
    assert policy.input_keys == expected_keys + (["force_normalised"] if force else [])
    path = tmp_path / "p.pt2"
    export_pt2(policy, random_observations(info, policy.input_keys, 4, seed=1), path)
    obs = random_observations(info, policy.input_keys, 1000)
    want = eager_actions(actor, policy.input_keys, obs)
    torch.testing.assert_close(run_pt2(path)(*obs), want, atol=1e-5, rtol=0)
    torch.testing.assert_close(run_pt2(path)(*[o[:1] for o in obs]), want[:1], atol=1e-5, rtol=0)  # batch 1


_STANDALONE = r"""
import json, sys
import numpy as np
import torch
import onnxruntime as ort
d = sys.argv[1]
meta = json.load(open(f"{d}/policy_epoch_300.json"))
names = [i["name"] for i in meta["inputs"]]
data = np.load(f"{d}/obs.npz")
obs = [torch.from_numpy(data[n]) for n in names]
pt2 = torch.export.load(f"{d}/" + meta["files"]["pt2"]).module()
a_pt2 = pt2(*obs).detach().numpy()
sess = ort.InferenceSession(f"{d}/" + meta["files"]["onnx"], providers=["CPUExecutionProvider"])
a_onnx = sess.run(None, {n: data[n] for n in names})[0]
np.savez(f"{d}/actions.npz", pt2=a_pt2, onnx=a_onnx)
assert not any(m == "msvf_rl" or m.startswith("msvf_rl.") for m in sys.modules), "msvf_rl was imported"
assert "hydra" not in sys.modules and "torchrl" not in sys.modules
print("standalone ok")
"""


@pytest.mark.slow
def test_exported_run_runs_without_msvf_rl(tmp_path, capfd):
    """Export an archived R3xSO3 VIC run, then run both artifacts in a fresh interpreter whose
    sys.path cannot reach msvf_rl, and compare with the eager actor."""
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    run = tmp_path / "run"
    shutil.copytree(BOX3D_VIC, run, ignore=shutil.ignore_patterns("eval", "export"))
    out = tmp_path / "export"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        meta = export_policy(run, out_dir=out, n_random=2000, n_recorded=0)
    # torch's exporter talks about itself (torchvision ops, its pytree, the shared batch axis);
    # export silences exactly those messages, so a user sees only what concerns the policy.
    said = [str(w.message) for w in caught] + capfd.readouterr().err.splitlines()
    noise = ("torchvision is not installed", "LeafSpec", "The axis name: batch")
    assert not [m for m in said if any(n in m for n in noise)], said
    assert meta["checks"]["pt2_random"]["passed"] and meta["checks"]["onnx_random"]["passed"]
    assert [i["name"] for i in meta["inputs"]] == ["x_hat", "pose"]
    assert meta["output"]["shape"] == ["batch", 12]
    assert [a["kind"] for a in meta["action_layout"]] == ["command"] * 6 + ["gain"] * 6
    assert meta["limits"]["command"]["linear_indices"] == [0, 1, 2]
    assert json.loads((out / "policy_epoch_300.json").read_text())["config"]["env"]["name"] == "box3d"
    # one file per format: the .onnx holds its weights (a policy.onnx.data beside it, torch's default,
    # was a second file to carry to the robot)
    assert sorted(p.name for p in out.iterdir()) == ["policy_epoch_300.json", "policy_epoch_300.onnx",
                                                    "policy_epoch_300.pt2"]

    from msvf_rl.api import load_policy

    loaded = load_policy(run)
    obs = random_observations(loaded.info, loaded.input_keys, 1000, seed=11)
    import numpy as np

    np.savez(out / "obs.npz", **{k: o.numpy() for k, o in zip(loaded.input_keys, obs)})
    script = tmp_path / "standalone.py"
    script.write_text(_STANDALONE)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    # run from tmp_path with -I (isolated: no cwd, no PYTHONPATH, no user site on sys.path), so an
    # editable install's path hook is the only way msvf_rl could be found, and the script
    # asserts it was not imported.
    res = subprocess.run([sys.executable, "-I", str(script), str(out)], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "standalone ok" in res.stdout
    got = np.load(out / "actions.npz")
    want = eager_actions(loaded.actor, loaded.input_keys, obs).numpy()
    assert np.abs(got["pt2"] - want).max() <= 1e-5
    assert np.abs(got["onnx"] - want).max() <= 1e-5


def test_export_formats_may_be_one_string():
    # "pt2" is one format (the CLI's format=pt2), not the letters p, t, 2
    with pytest.raises(ValueError, match=r"format 'xyz' is not valid; valid: \['pt2', 'onnx'\]"):
        export_policy("no_run", formats="xyz")


def test_onnx_export_without_its_packages_fails_before_writing(tmp_path, monkeypatch):
    # onnxruntime (the check) once failed with a traceback after the .pt2 and .onnx were written
    pytest.importorskip("onnxscript")
    run = tmp_path / "run"
    shutil.copytree(BOX3D_VIC, run, ignore=shutil.ignore_patterns("eval", "export"))
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import fails, as when not installed
    with pytest.raises(RuntimeError, match=r"format=onnx needs onnxruntime: pip install 'msvf_rl\[export\]' "
                                           r"\(or format=pt2, or check=false\); nothing was written"):
        export_policy(run, out_dir=tmp_path / "out")
    assert not (tmp_path / "out").exists()
    meta = export_policy(run, formats="onnx", out_dir=tmp_path / "out", check=False)  # no check: no onnxruntime
    assert meta["files"] == {"onnx": "policy_epoch_300.onnx"} and meta["checks"] == {}


def test_export_cli_rejects_bad_arguments(capsys):
    from msvf_rl.export import main

    for argv, match in [(["run=x", "formt=onnx"], "key one of"), (["run=x", "format=tflite"], "format=tflite"),
                        (["epoch=3"], "run=<run_dir> is required")]:
        with pytest.raises(SystemExit):
            main(argv)
        assert match in capsys.readouterr().err


@pytest.mark.parametrize("manifold, command_dim, linear, angular", [
    ("R2xSO2", 3, [0, 1], [2]), ("R3xSO3", 6, [0, 1, 2], [3, 4, 5]), ("R2", 2, [0, 1], []), ("R3", 3, [0, 1, 2], [])])
def test_sidecar_command_limits_split_linear_and_angular(manifold, command_dim, linear, angular, tmp_path):
    """The sidecar's linear/angular command indices follow the manifold (R2xSO2 once had 1
    linear and 2 angular indices)."""
    import msvf_rl
    from msvf_rl.export import sidecar

    cfg = msvf_rl.compose_config()
    info = dict(manifold=manifold, command_dim=command_dim, gain_dim=0, max_steps=300, command_limits=(0.3, 1.0),
                pose_dim=3, force_dim=3, has_quaternion=False)
    meta = sidecar(cfg, info, ["x_hat", "pose"], 1, tmp_path, files={}, checks={})
    assert meta["limits"]["command"]["linear_indices"] == linear
    assert meta["limits"]["command"]["angular_indices"] == angular
