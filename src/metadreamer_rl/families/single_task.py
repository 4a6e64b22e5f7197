"""Single-task gymnasium environments over the batched meta-environments.

For users of plain gymnasium tools: ``gymnasium.make("metadreamer_rl/Navigation2D-v0",
goal=(1.0, 0.5))`` runs one task. The dynamics are the batched env's with a batch of one, so
there is a single implementation of every family.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium
import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, OneHot, TensorSpec

from metadreamer_rl import keys
from metadreamer_rl.families.base import MetaEnv
from metadreamer_rl.families.cartpole import CartPoleEnv
from metadreamer_rl.families.navigation2d import Navigation2DEnv
from metadreamer_rl.families.pick_place import PickPlaceEnv
from metadreamer_rl.families.walker2d import Walker2DEnv
from metadreamer_rl.tasks import TaskSet

__all__ = [
    "CartPoleGymEnv",
    "Navigation2DGymEnv",
    "PickPlaceGymEnv",
    "SingleTaskGymEnv",
    "Walker2DGymEnv",
    "register_gymnasium_envs",
]


def _to_gym_space(spec: TensorSpec) -> gymnasium.Space:
    """The gymnasium space of one row of a batched TorchRL spec."""
    if isinstance(spec, OneHot):
        return gymnasium.spaces.Discrete(spec.space.n)
    shape = tuple(spec.shape[1:])
    if isinstance(spec, Bounded):
        return gymnasium.spaces.Box(
            spec.space.low[0].numpy(), spec.space.high[0].numpy(), shape, np.float32
        )
    return gymnasium.spaces.Box(-np.inf, np.inf, shape, np.float32)


class SingleTaskGymEnv(gymnasium.Env):
    """One task of a family as a gymnasium env; ``info`` carries the task's factors.

    Args:
        env_class: the batched env class of the family.
        factors: the task's factor values, in the family's column order.
        allow_extrapolation: accept factors outside the meta-training ranges.
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 (gymnasium's convention)

    def __init__(
        self,
        env_class: type[MetaEnv],
        factors: Sequence[float],
        *,
        allow_extrapolation: bool = False,
    ) -> None:
        # A plain nested list: the family's validation names a factor that holds no number.
        tasks = TaskSet(env_class.family, [list(factors)], allow_extrapolation=allow_extrapolation)
        self._env = env_class(tasks, seed=0)
        self.observation_space = _to_gym_space(self._env.observation_spec[keys.OBSERVATION])
        self.action_space = _to_gym_space(self._env.action_spec)
        self._info = dict(
            zip(env_class.family.factor_names, tasks.factors[0].tolist(), strict=True)
        )

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Starts an episode (the start state follows ``seed`` when given)."""
        super().reset(seed=seed)
        if seed is not None:
            self._env.set_seed(seed)
        td = self._env.reset()
        return td[keys.OBSERVATION][0].numpy(), dict(self._info)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """One step; ``action`` is an index (discrete families) or an array."""
        if isinstance(self.action_space, gymnasium.spaces.Discrete):
            if not self.action_space.contains(action):
                raise ValueError(
                    f"action must be an integer in [0, {self.action_space.n}), got {action!r}"
                )
            tensor = torch.nn.functional.one_hot(torch.tensor([int(action)]), self.action_space.n)
        else:
            tensor = torch.as_tensor(np.asarray(action, dtype=np.float32)).reshape(1, -1)
        out = self._env.step(TensorDict({keys.ACTION: tensor}, batch_size=[1]))[keys.NEXT]
        return (
            out[keys.OBSERVATION][0].numpy(),
            float(out[keys.REWARD][0, 0]),
            bool(out[keys.TERMINATED][0, 0]),
            bool(out[keys.TRUNCATED][0, 0]),
            dict(self._info),
        )


class Navigation2DGymEnv(SingleTaskGymEnv):
    """One Navigation-2D task: move from the origin to ``goal``."""

    def __init__(self, goal: Sequence[float] = (0.0, 1.0), **kwargs: Any) -> None:
        super().__init__(Navigation2DEnv, list(goal), **kwargs)


class CartPoleGymEnv(SingleTaskGymEnv):
    """One CartPole task with the given gravity (m/s^2) and force magnitude (N)."""

    def __init__(self, gravity: float = 9.8, force_mag: float = 10.0, **kwargs: Any) -> None:
        super().__init__(CartPoleEnv, [gravity, force_mag], **kwargs)


class Walker2DGymEnv(SingleTaskGymEnv):
    """One Walker-2D task with the given gravity (m/s^2) and goal velocity (m/s)."""

    def __init__(self, gravity: float = 9.81, v_goal: float = 0.0, **kwargs: Any) -> None:
        super().__init__(Walker2DEnv, [gravity, v_goal], **kwargs)


class PickPlaceGymEnv(SingleTaskGymEnv):
    """One Pick-Place task: Meta-World's pick-place-v3 with the goal at ``x_goal`` (hidden)."""

    def __init__(self, x_goal: float = 0.0, **kwargs: Any) -> None:
        super().__init__(PickPlaceEnv, [x_goal], **kwargs)


GYM_IDS = {
    "metadreamer_rl/Navigation2D-v0": Navigation2DGymEnv,
    "metadreamer_rl/CartPole-v0": CartPoleGymEnv,
    "metadreamer_rl/Walker2D-v0": Walker2DGymEnv,
    "metadreamer_rl/PickPlace-v0": PickPlaceGymEnv,
}


def register_gymnasium_envs() -> None:
    """Registers the single-task envs with gymnasium (idempotent; done on import)."""
    for env_id, cls in GYM_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=f"{__name__}:{cls.__name__}")
