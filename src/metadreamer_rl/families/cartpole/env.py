"""The batched CartPole meta-environment (one gravity and force magnitude per batch row)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Categorical, OneHot, TensorSpec, Unbounded

from metadreamer_rl.families.base import MetaEnv
from metadreamer_rl.families.cartpole.defaults import RUN_DEFAULTS
from metadreamer_rl.families.cartpole.physics import (
    THETA_THRESHOLD,
    X_THRESHOLD,
    CartPolePhysics,
    cartpole_step,
    push_direction,
    shaped_reward,
)
from metadreamer_rl.families.cartpole.speculate import speculate_gravity_and_force
from metadreamer_rl.families.cartpole.task import CARTPOLE

__all__ = ["CartPoleEnv"]


class CartPoleEnv(MetaEnv):
    """Gymnasium's cart-pole dynamics with per-task gravity and force, batched over tasks.

    Observation ``(x, x_dot, theta, theta_dot)`` ``[B, 4]``; action one-hot ``[B, 2]`` (push
    left, push right), or an index ``[B]`` with ``categorical_action_encoding=True``. Reward: the
    appendix's shaped reward of the reached state (see `shaped_reward` for the reading of
    ``theta_thrd``). Start states are uniform in [-0.05, 0.05]^4 as in gymnasium. Termination:
    the pole passes 12 degrees, or the cart leaves [-2.4, 2.4] (gymnasium's rule, which the
    appendix's observation range of +/-4.8 = twice the track limit implies); truncation at 100.

    Example:
        >>> from metadreamer_rl.families.cartpole import CARTPOLE, CartPoleEnv
        >>> env = CartPoleEnv(CARTPOLE.sample_uniform(16, seed=0), seed=0)
        >>> td = env.rollout(10, break_when_any_done=False)
        >>> td["next", "reward"].shape
        torch.Size([16, 10, 1])
    """

    family = CARTPOLE
    state_dim = 4
    action_dim = 2  # one-hot width
    horizon = int(CARTPOLE.constants["horizon"])
    run_defaults = RUN_DEFAULTS

    def __init__(self, tasks, *, categorical_action_encoding: bool = False, **kwargs) -> None:
        self.categorical_action_encoding = categorical_action_encoding
        super().__init__(tasks, **kwargs)

    def _make_observation_spec(self) -> TensorSpec:
        return Unbounded(shape=(*self.batch_size, 4), device=self.device)

    def _make_action_spec(self) -> TensorSpec:
        if self.categorical_action_encoding:
            return Categorical(2, shape=self.batch_size, device=self.device)
        return OneHot(2, shape=(*self.batch_size, 2), dtype=torch.int64, device=self.device)

    def _initial_state(self, num: int) -> torch.Tensor:
        u = torch.rand(num, 4, generator=self._generator, device=self.device)
        return 0.1 * u - 0.05

    def _transition(self, state, action, factors) -> torch.Tensor:
        if self.categorical_action_encoding:
            direction = (2 * action - 1).unsqueeze(-1).to(state.dtype)
        else:
            direction = push_direction(action)
        return cartpole_step(state, direction, factors[:, 0:1], factors[:, 1:2])

    def _reward(self, state, action, next_state, factors) -> torch.Tensor:
        return shaped_reward(next_state)

    @classmethod
    def is_terminal(cls, observation: torch.Tensor) -> torch.Tensor:
        """Pole beyond 12 degrees or cart beyond 2.4 m: bool ``[..., 1]``."""
        x, theta = observation[..., 0:1], observation[..., 2:3]
        return (x.abs() > X_THRESHOLD) | (theta.abs() > THETA_THRESHOLD)

    @classmethod
    def physics_prior(cls) -> CartPolePhysics:
        """The cart-pole equations with gravity and force left to the decoder."""
        return CartPolePhysics()

    @classmethod
    def speculate_factors(cls, transitions: TensorDictBase) -> torch.Tensor:
        """Gravity and force ``[..., 2]`` from transitions ``[..., T]`` with one-hot actions."""
        return speculate_gravity_and_force(transitions)
