"""The batched Pick-Place meta-environment: Meta-World's pick-place-v3, one goal per batch row."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, TensorSpec, Unbounded

from metadreamer_rl.families.base import MetaEnv, never_terminal
from metadreamer_rl.families.pick_place import simulator as sim
from metadreamer_rl.families.pick_place.defaults import RUN_DEFAULTS
from metadreamer_rl.families.pick_place.speculate import speculate_goal_x
from metadreamer_rl.families.pick_place.start import (
    DEFAULT_OBJECT_XY,
    check_object_clear_of_goals,
    checked_object_xy,
    goal_position,
    object_starts,
    task_vector,
)
from metadreamer_rl.families.pick_place.task import PICK_PLACE

__all__ = ["PickPlaceEnv"]


class PickPlaceEnv(MetaEnv):
    """Meta-World pick-place-v3 with the goal's x as the task, stepped row by row.

    Observation: Meta-World's 39 values (hand, gripper opening, object pose, then the previous
    frame of these 18) with the goal's three slots zeroed, i.e. Meta-World's
    ``partially_observable`` observation (the paper's table lists the first 11). Meta-World
    clips an observable goal's x to [-0.1, 0.1]; hidden, that clip never applies. Action: hand
    displacement and gripper effort ``[B, 4]`` in [-1, 1]. Reward: Meta-World's own
    pick-place-v3 reward (its default ``"v2"`` version: a grasp term and a placement term, as
    the appendix describes, 10 once the object is within 5 cm of the goal). Meta-World never
    terminates an episode; truncation at 500 steps (its ``max_path_length``).

    The object starts at ``object_xy`` (default: Meta-World's fixed start ``(0, 0.6)``), or,
    with ``object_xy=None``, at a seeded random point of Meta-World's object box (y below 0.64,
    see task.py). A fixed start within 0.15 of a task's goal is rejected with a ValueError
    (Meta-World's reset would loop forever on it). The env's seed matters only for random
    starts: Meta-World's steps are deterministic.

    One Meta-World instance serves all rows: each step writes the row's state (observation,
    MuJoCo state, reset constants; see simulator.py) into it before Meta-World's ``step``, so
    transitions are functions of ``(state, action, factors)``.

    Example:
        >>> from metadreamer_rl.families.pick_place import PICK_PLACE, PickPlaceEnv
        >>> env = PickPlaceEnv(PICK_PLACE.grid([3]), seed=0)
        >>> env.rollout(5).shape
        torch.Size([3, 5])
    """

    family = PICK_PLACE
    state_dim = sim.OBSERVATION_DIM
    action_dim = 4
    analysis = "metadreamer_rl.families.pick_place.analysis"
    simulator_state_dim = sim.STATE_DIM
    horizon = int(PICK_PLACE.constants["horizon"])
    run_defaults = RUN_DEFAULTS

    def __init__(
        self, tasks: Any, *, object_xy: tuple[float, float] | None = DEFAULT_OBJECT_XY, **kwargs
    ) -> None:
        # Set before the base class validates the tasks against the object start.
        self.object_xy = checked_object_xy(object_xy)
        self._instance = sim.make_instance()
        self._has_reset = False
        # Meta-World computes the reward inside its step; `_reward` hands it on.
        self._last_transition: tuple[torch.Tensor, torch.Tensor] | None = None
        super().__init__(tasks, **kwargs)

    def _unpack_tasks(self, tasks, task_ids, allow_extrapolation):
        factors, ids, allow = super()._unpack_tasks(tasks, task_ids, allow_extrapolation)
        if self.object_xy is not None:
            check_object_clear_of_goals(self.object_xy, factors[:, 0])
        return factors, ids, allow

    def _make_observation_spec(self) -> TensorSpec:
        return Unbounded(shape=(*self.batch_size, sim.OBSERVATION_DIM), device=self.device)

    def _make_action_spec(self) -> TensorSpec:
        return Bounded(-1.0, 1.0, shape=(*self.batch_size, 4), device=self.device)

    def _observe(self, state: torch.Tensor) -> torch.Tensor:
        return state[..., : sim.OBSERVATION_DIM].to(torch.float32)

    def _initial_state(self, num: int) -> torch.Tensor:
        objects = object_starts(num, self.object_xy, self._generator)
        goals = self._factors[:num, 0].tolist()
        rows = [
            sim.reset_state(self._instance, task_vector(obj, x_goal))
            for obj, x_goal in zip(objects, goals, strict=True)
        ]
        self._has_reset = True
        return torch.from_numpy(np.stack(rows)).to(self.device)

    def _transition(self, state, action, factors) -> torch.Tensor:
        if not self._has_reset:
            raise RuntimeError("PickPlaceEnv: call reset() before step()")
        states = state.detach().to("cpu", torch.float64).numpy()
        actions = action.detach().to("cpu", torch.float32).numpy()
        rows, rewards = [], []
        for row, x_goal in enumerate(factors[:, 0].tolist()):
            next_row, reward = sim.step_state(
                self._instance, states[row], goal_position(x_goal), actions[row]
            )
            rows.append(next_row)
            rewards.append(reward)
        next_state = torch.from_numpy(np.stack(rows)).to(self.device)
        reward = torch.tensor(rewards, dtype=torch.float32, device=self.device).unsqueeze(-1)
        self._last_transition = (next_state, reward)
        return next_state

    def _reward(self, state, action, next_state, factors) -> torch.Tensor:
        if self._last_transition is None or self._last_transition[0] is not next_state:
            raise RuntimeError(
                "PickPlaceEnv: the reward comes from Meta-World's step in _transition; "
                "call _transition first and pass its result"
            )
        return self._last_transition[1]

    @classmethod
    def is_terminal(cls, observation: torch.Tensor) -> torch.Tensor:
        """Meta-World never ends an episode early: episodes end at the horizon."""
        return never_terminal(observation)

    @classmethod
    def speculate_factors(cls, transitions: TensorDictBase) -> torch.Tensor:
        """Goal x ``[..., 1]`` from transitions ``[..., T]`` (see `speculate_goal_x`)."""
        return speculate_goal_x(transitions)
