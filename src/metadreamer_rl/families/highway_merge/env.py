"""The batched Highway-Merging meta-environments v0 and v1 (one task per batch row, in torch).

The default backend for training: the dynamics of `dynamics.py` (highway-env's kinematics, IDM
and collision rule at its 15 Hz, our lane change and interactive rear models), the appendix's
observation (`observation.py`) and reward (`reward.py`). `reference.py` runs the same scenario
on highway-env and lists where the two differ.
"""

from __future__ import annotations

import abc
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.data import Categorical, OneHot, TensorSpec, Unbounded

from metadreamer_rl.families.base import MetaEnv
from metadreamer_rl.families.highway_merge import state as sim
from metadreamer_rl.families.highway_merge.context import RearResponseFeatures
from metadreamer_rl.families.highway_merge.decoder import VehicleKinematicsTransition
from metadreamer_rl.families.highway_merge.defaults import (
    RUN_DEFAULTS,
    V0_EXPLORATION_ACTION_WEIGHTS,
    V0_RUN_DEFAULTS,
)
from metadreamer_rl.families.highway_merge.dynamics import (
    RearModel,
    hidas_rear_acceleration,
    proportional_rear_acceleration,
    simulate,
)
from metadreamer_rl.families.highway_merge.layout import NUM_ACTIONS, OBSERVATION_DIM
from metadreamer_rl.families.highway_merge.observation import (
    observation_is_terminal,
    observe,
    slot_change_weights,
)
from metadreamer_rl.families.highway_merge.reward import total_reward
from metadreamer_rl.families.highway_merge.scenario import initial_states
from metadreamer_rl.families.highway_merge.speculate import (
    speculate_hidas_factors,
    speculate_proportional_factors,
)
from metadreamer_rl.families.highway_merge.task import (
    HIGHWAY_MERGE_V0,
    HIGHWAY_MERGE_V1,
    SCENARIO,
)
from metadreamer_rl.tasks import TaskFamily

__all__ = ["HighwayMergeEnv", "HighwayMergeV0Env", "HighwayMergeV1Env", "action_indices"]


def action_indices(action: torch.Tensor, categorical: bool) -> torch.Tensor:
    """Action indices ``[...]`` from one-hot ``[..., 5]`` or categorical ``[...]`` actions."""
    return action.long() if categorical else action.argmax(-1)


class HighwayMergeEnv(MetaEnv):
    """Shared part of v0 and v1: a batch of merging scenarios, one task per row.

    Observation: the appendix's 20 normalised dimensions (layout.py) ``[B, 20]``, not clipped
    (typical values lie in [-1, 1]; a vehicle beyond the dy range reads beyond it); action one-hot
    ``[B, 5]`` (idle, lane left, lane right, accelerate, decelerate) or an index ``[B]`` with
    ``categorical_action_encoding=True``. The simulator state (``_state``, `state.py`) is wider
    and float64, as highway-env's: in float32 positions of 300-600 m drift from highway-env's by
    millimetres within an episode (costing no speed on CPU, where per-op overhead dominates).
    Episodes end on a crash or when the ego passes the end of the merging area; truncation at
    20 decisions.
    """

    state_dim = OBSERVATION_DIM
    action_dim = NUM_ACTIONS
    simulator_state_dim = sim.STATE_DIM
    horizon = int(SCENARIO["horizon"])
    run_defaults = RUN_DEFAULTS
    rear_model: ClassVar[RearModel]

    def __init__(self, tasks: Any, *, categorical_action_encoding: bool = False, **kwargs) -> None:
        self.categorical_action_encoding = categorical_action_encoding
        super().__init__(tasks, **kwargs)

    @abc.abstractmethod
    def traffic_speed(self, factors: torch.Tensor) -> torch.Tensor:
        """The main-lane traffic's desired speed ``[B]`` of each task."""

    def _make_observation_spec(self) -> TensorSpec:
        return Unbounded(shape=(*self.batch_size, OBSERVATION_DIM), device=self.device)

    def _make_action_spec(self) -> TensorSpec:
        if self.categorical_action_encoding:
            return Categorical(NUM_ACTIONS, shape=self.batch_size, device=self.device)
        return OneHot(
            NUM_ACTIONS,
            shape=(*self.batch_size, NUM_ACTIONS),
            dtype=torch.int64,
            device=self.device,
        )

    def _initial_state(self, num: int) -> torch.Tensor:
        return initial_states(self.traffic_speed(self._factors).double(), self._generator)

    def _transition(self, state, action, factors) -> torch.Tensor:
        index = action_indices(action, self.categorical_action_encoding)
        return simulate(state, index, self.traffic_speed(factors), factors, type(self).rear_model)

    def _reward(self, state, action, next_state, factors) -> torch.Tensor:
        index = action_indices(action, self.categorical_action_encoding)
        with torch.inference_mode():  # less per-op overhead; the cast is an ordinary tensor
            reward = total_reward(state, index, next_state)
        return reward.float()

    def _observe(self, state: torch.Tensor) -> torch.Tensor:
        with torch.inference_mode():
            observation = observe(state)
        return observation.float()

    @classmethod
    def is_terminal(cls, observation: torch.Tensor) -> torch.Tensor:
        """Passed the merge end, or overlapping the first front/rear vehicle: bool ``[..., 1]``."""
        return observation_is_terminal(observation)

    @classmethod
    def transition_error_weights(
        cls, observation: torch.Tensor, next_observation: torch.Tensor
    ) -> torch.Tensor:
        """0 on a neighbour slot whose vehicle changed, else 1 (`slot_change_weights`)."""
        return slot_change_weights(observation, next_observation)

    @classmethod
    def transition_model(cls, latent_dim: int, hidden_dim: int) -> nn.Module:
        """Section 4.2's vehicle decoder (patterns a-d), for ``make_decoder(physics=True)``.

        Positions follow ``p + v dt + a dt^2 / 2``, not the paper's ``p + v dt``: over a 1 s
        decision a lane change moves the ego 2.2 m from lateral rest, which the Euler law
        cannot represent. Fitted to real v0 transitions with the true factors as latent (1500
        Adam steps), the next-state error fell from 0.128 (Euler) to 0.053.

        The ego's acceleration reaches the other vehicles without gradient (``isolate_ego``):
        trained through their relative slots as well, it learnt a bias for every action, which
        v0's rear vehicle then multiplies by ``p`` (``ego_acc_error``, Table 1's family
        metrics in docs/results.md).
        """
        return VehicleKinematicsTransition(
            latent_dim,
            hidden_dim=hidden_dim,
            position_update="constant_acceleration",
            isolate_ego=True,
        )


class HighwayMergeV0Env(HighwayMergeEnv):
    """Highway-Merging-v0: rear vehicle ``a_rear = p * a_ego``; factors ``(p, traffic_speed)``.

    Example:
        >>> from metadreamer_rl.families.highway_merge import HIGHWAY_MERGE_V0, HighwayMergeV0Env
        >>> env = HighwayMergeV0Env(HIGHWAY_MERGE_V0.sample_uniform(8, seed=0), seed=0)
        >>> env.rollout(5, break_when_any_done=False)["next", "observation"].shape
        torch.Size([8, 5, 20])
    """

    family: ClassVar[TaskFamily] = HIGHWAY_MERGE_V0
    rear_model = staticmethod(proportional_rear_acceleration)
    analysis = "metadreamer_rl.families.highway_merge.analysis"
    exploration_action_weights = V0_EXPLORATION_ACTION_WEIGHTS
    run_defaults = V0_RUN_DEFAULTS

    def traffic_speed(self, factors: torch.Tensor) -> torch.Tensor:
        """Factor column 1."""
        return factors[:, 1]

    @classmethod
    def context_features(cls) -> nn.Module:
        """The rear vehicle's response to the ego per tuple (see context.py)."""
        return RearResponseFeatures()

    @classmethod
    def speculate_factors(cls, transitions: TensorDictBase) -> torch.Tensor:
        """``(p, traffic_speed)`` ``[..., 2]`` from transitions ``[..., T]`` (see speculate.py)."""
        return speculate_proportional_factors(transitions)


class HighwayMergeV1Env(HighwayMergeEnv):
    """Highway-Merging-v1: Hidas-style yielding rear vehicle; factors ``(Dv [mph], b_f)``.

    The traffic speed is fixed at ``SCENARIO["v1_traffic_speed"]`` (25 m/s).
    """

    family: ClassVar[TaskFamily] = HIGHWAY_MERGE_V1
    rear_model = staticmethod(hidas_rear_acceleration)

    def traffic_speed(self, factors: torch.Tensor) -> torch.Tensor:
        """The constant v1 traffic speed for every row."""
        return torch.full_like(factors[:, 0], SCENARIO["v1_traffic_speed"])

    @classmethod
    def speculate_factors(cls, transitions: TensorDictBase) -> torch.Tensor:
        """``(Dv, b_f)`` ``[..., 2]`` from transitions ``[..., T]`` (see speculate.py)."""
        return speculate_hidas_factors(transitions)
