"""Reuse example: the msvf_rl policy modules in a plain TorchRL PPO pipeline.

TorchRL's own gym-free ``PendulumEnv`` gets one small transform that writes the phase-space
tangent ``x_hat = (wrap(theta), theta_dot / 8)`` (manifold "R2", upright goal at 0) and maps the
policy's 2-D command back to the pendulum's torque, ``u = a_0 + a_1`` (the linear nominal
``-x_hat`` then is a PD controller). Everything else is stock TorchRL: Collector, GAE,
ClipPPOLoss; the modules are configured by in_keys/out_keys only.

    python examples/torchrl_pendulum_ppo.py --iterations 20
"""

from __future__ import annotations

import argparse

import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector
from torchrl.data import Bounded, Unbounded
from torchrl.envs import Compose, PendulumEnv, StepCounter, Transform, TransformedEnv
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from msvf_rl.geometry import wrap_angle
from msvf_rl.modules import find_msvf, make_actor, make_critic

THETADOT_SCALE = 8.0  # the pendulum's max speed


class PendulumPhaseTangent(Transform):
    """th, thdot -> x_hat (R2 tangent); 2-D command -> 1-D torque on the way in."""

    def __init__(self) -> None:
        super().__init__(in_keys=["th", "thdot"], out_keys=["x_hat"],
                         in_keys_inv=["action"], out_keys_inv=["action"])

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        x_hat = torch.stack([wrap_angle(next_tensordict["th"]),
                             next_tensordict["thdot"] / THETADOT_SCALE], dim=-1)
        return next_tensordict.set("x_hat", x_hat)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def _inv_apply_transform(self, action: torch.Tensor) -> torch.Tensor:
        return action.sum(-1, keepdim=True)

    def transform_observation_spec(self, observation_spec):
        observation_spec["x_hat"] = Unbounded(shape=(*observation_spec.shape, 2), dtype=torch.float32)
        return observation_spec

    def transform_input_spec(self, input_spec):
        action = input_spec["full_action_spec", "action"]
        input_spec["full_action_spec", "action"] = Bounded(
            low=-2.0, high=2.0, shape=(*action.shape[:-1], 2), dtype=action.dtype)
        return input_spec


def make_pendulum_env(max_steps: int = 100, seed: int = 0) -> TransformedEnv:
    env = TransformedEnv(PendulumEnv(seed=seed), Compose(PendulumPhaseTangent(), StepCounter(max_steps)))
    return env


def main(iterations: int = 20, frames_per_batch: int = 200, method: str = "msvf_residual",
         seed: int = 0, verbose: bool = True) -> dict:
    torch.manual_seed(seed)
    env = make_pendulum_env(seed=seed)
    # The residual reads the same tangent here; an insertion task would pass ("pose", "force_normalised").
    actor = make_actor(method, "R2", command_dim=2, gain_dim=0, residual_in_dim=2,
                       nominal_key="x_hat", residual_keys=("x_hat",), spec=env.action_spec)
    critic = make_critic(["x_hat"], 2)
    collector = Collector(env, actor, frames_per_batch=frames_per_batch,
                          total_frames=frames_per_batch * iterations,
                          auto_register_policy_transforms=False)  # no recurrent state to track
    advantage = GAE(gamma=0.99, lmbda=0.95, value_network=critic, average_gae=True)
    loss_module = ClipPPOLoss(actor, critic, clip_epsilon=0.2, entropy_coeff=0.01)
    optim = torch.optim.Adam(loss_module.parameters(), lr=3e-4)
    msvf = find_msvf(actor)
    before = torch.cat([p.detach().flatten().clone() for p in actor.parameters()])
    history = []
    for i, batch in enumerate(collector):
        with torch.no_grad():
            advantage(batch)
        for _ in range(4):  # mini-epochs over the whole batch
            losses = loss_module(batch)
            loss = losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"]
            if msvf is not None:
                loss = loss + msvf.fix_center_loss()  # a constant with the default center
            optim.zero_grad()
            loss.backward()
            optim.step()
        reward = batch["next", "reward"].mean().item()
        history.append({"loss": loss.item(), "reward": reward})
        if verbose:
            print(f"iter {i:3d}  loss {loss.item():8.4f}  mean reward {reward:8.4f}")
    collector.shutdown()
    after = torch.cat([p.detach().flatten() for p in actor.parameters()])
    return {"history": history, "param_change": (after - before).abs().max().item()}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=20)
    parser.add_argument("--frames-per-batch", type=int, default=200)
    parser.add_argument("--method", default="msvf_residual",
                        choices=["mlp", "msvf", "linear_residual", "msvf_residual"])
    args = parser.parse_args()
    main(args.iterations, args.frames_per_batch, args.method)
