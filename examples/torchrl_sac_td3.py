"""Train the MSVF + residual actor with TorchRL's SACLoss and TD3Loss (a few hundred frames each).

``python examples/torchrl_sac_td3.py [--frames 400] [--task box2d]``

Shows that the actor and env plug into generic TorchRL off-policy losses without guessing:
``make_actor(spec=env.action_spec)`` keeps the per-env action spec (batch dimensions dropped),
so ``SACLoss``' automatic target entropy is ``-action_dim`` (not ``-num_envs * action_dim``)
and ``TD3Loss`` reads its bounds from the env's ``Bounded`` spec (command box bounds that
contain the norm limits the env clips to, gains [-1, 1]). The actor is built with
``safe=False``: sampled actions are never clamped to the spec, the env clips them. Prints the
losses and checks that gradients reach the MSVF's parameters. Not a tuned training setup.
"""

from __future__ import annotations

import argparse

import torch
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.modules import ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate, TD3Loss

import msvf_rl
from msvf_rl.modules import find_msvf


class QValue(nn.Module):
    """Q(pose, action) MLP."""

    def __init__(self, in_dim: int, hidden: int = 64) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, 1))

    def forward(self, pose: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([pose, action], dim=-1))


def train(loss_name: str, task: str, frames: int, num_envs: int = 4, seed: int = 0) -> dict:
    torch.manual_seed(seed)
    env = msvf_rl.build_env(task=task, num_envs=num_envs, seed=seed, vic=True)
    info_env = env.base_env
    models = msvf_rl.build_actor(env=env, spec=env.action_spec)
    actor = models.actor
    action_dim = info_env.action_dim
    q = ValueOperator(QValue(env.observation_spec["pose"].shape[-1] + action_dim),
                      in_keys=["pose", "action"], out_keys=["state_action_value"])
    if loss_name == "sac":
        loss = SACLoss(actor, q, num_qvalue_nets=2)  # target entropy "auto": from actor.spec
        assert float(loss.target_entropy) == -action_dim, loss.target_entropy
    else:
        loss = TD3Loss(actor, q, action_spec=actor.spec, num_qvalue_nets=2)
    loss.make_value_estimator(gamma=0.99)
    target = SoftUpdate(loss, eps=0.95)
    optim = torch.optim.Adam(loss.parameters(), lr=3e-4)
    rb = ReplayBuffer(storage=LazyTensorStorage(frames))
    collector = Collector(env, actor, frames_per_batch=num_envs * 25, total_frames=frames,
                          auto_register_policy_transforms=False)  # no recurrent state to track
    msvf = find_msvf(actor)
    out = {}
    for i, batch in enumerate(collector):
        rb.extend(batch.reshape(-1))
        for _ in range(4):
            sample = rb.sample(64)
            losses = loss(sample)
            total = sum(v for k, v in losses.items() if k.startswith("loss_"))
            optim.zero_grad()
            total.backward()
            msvf_grad = sum(float(p.grad.abs().sum()) for p in msvf.parameters() if p.grad is not None)
            optim.step()
            target.step()
        out = {k: round(float(v.detach()), 4) for k, v in losses.items() if k.startswith("loss_")}
        print(f"{loss_name} batch {i}: frames {(i + 1) * batch.numel()}, {out}, |grad MSVF| {msvf_grad:.3g}")
    collector.shutdown()
    if msvf_grad == 0.0:
        raise RuntimeError(f"{loss_name}: no gradient reached the MSVF")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--task", default="box2d")
    args = ap.parse_args()
    torch.set_num_threads(1)
    for name in ("sac", "td3"):
        train(name, args.task, args.frames)


if __name__ == "__main__":
    main()
