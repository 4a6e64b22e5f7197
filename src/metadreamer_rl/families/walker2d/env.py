"""The batched Walker-2D meta-environment (one gravity and goal velocity per batch row)."""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, TensorSpec, Unbounded

from metadreamer_rl.families.base import MetaEnv
from metadreamer_rl.families.walker2d import simulator as sim
from metadreamer_rl.families.walker2d.defaults import RUN_DEFAULTS
from metadreamer_rl.families.walker2d.reward import goal_velocity_reward, is_healthy
from metadreamer_rl.families.walker2d.speculate import speculate_walker_factors
from metadreamer_rl.families.walker2d.task import WALKER2D

__all__ = ["Walker2DEnv"]

_C = WALKER2D.constants


class Walker2DEnv(MetaEnv):
    """Gymnasium's Walker2d-v5 with per-task gravity and goal velocity, batched over tasks.

    Observation ``[B, 17]``: Walker2d-v5's (qpos without the root x, then qvel clipped to
    +/-10). Action: six joint torques ``[B, 6]`` in [-1, 1]. Reward: see
    `goal_velocity_reward`. Start states and the healthy rule (terminating) are v5's. The
    simulator state (``simulator_state_dim = 27``, float64) is the full qpos, qvel and the
    solver's warm start, so steps reproduce gymnasium's exactly (see `WalkerSimulator`).
    There is no physics prior: the decoder learns the whole transition, as in the paper.

    Args:
        tasks: as `MetaEnv`.
        horizon: episode length; default 1000, gymnasium's (the paper gives none).
        simulator_threads: threads that step the rows' MuJoCo simulations in parallel (see
            `WalkerSimulator`); worth it with a core free per thread, the results are the same.
        **kwargs: passed to `MetaEnv`.

    Example:
        >>> from metadreamer_rl.families.walker2d import WALKER2D, Walker2DEnv
        >>> env = Walker2DEnv(WALKER2D.sample_uniform(4, seed=0), seed=0)
        >>> env.rollout(5, break_when_any_done=False)["next", "observation"].shape
        torch.Size([4, 5, 17])
    """

    family = WALKER2D
    state_dim = 17
    action_dim = 6
    horizon = int(_C["horizon"])
    run_defaults = RUN_DEFAULTS
    analysis = "metadreamer_rl.families.walker2d.analysis"
    simulator_state_dim = sim.STATE_DIM
    # Every joint at full negative torque folds the walker in 6 steps, the soonest of the
    # action box's corners (tested).
    fall_action = -1.0

    def __init__(
        self, tasks, *, horizon: int | None = None, simulator_threads: int = 1, **kwargs
    ) -> None:
        if horizon is not None:
            if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
                raise ValueError(f"horizon must be a positive int, got {horizon!r}")
            self.horizon = horizon
        super().__init__(tasks, **kwargs)
        self._sim = sim.WalkerSimulator(
            self.batch_size[0], int(_C["frame_skip"]), threads=simulator_threads
        )
        self._dt = self._sim.timestep * self._sim.frame_skip
        # MuJoCo's precision: a float32 state would drift from gymnasium's within a few steps.
        self._state = self._state.double()

    def _make_observation_spec(self) -> TensorSpec:
        return Unbounded(shape=(*self.batch_size, self.state_dim), device=self.device)

    def _make_action_spec(self) -> TensorSpec:
        return Bounded(-1.0, 1.0, shape=(*self.batch_size, self.action_dim), device=self.device)

    def _gravity(self, factors: torch.Tensor) -> np.ndarray:
        return factors[:, 0].double().cpu().numpy()

    def _start_noise(self, num: int) -> np.ndarray:
        """v5's uniform reset noise on qpos and qvel ``[num, 18]``."""
        scale = _C["reset_noise_scale"]
        u = torch.rand(
            num, sim.NQ + sim.NV, generator=self._generator, dtype=torch.float64, device=self.device
        )
        return (scale * (2 * u - 1)).cpu().numpy()

    def _simulated_starts(self, noise: np.ndarray, factors: torch.Tensor) -> torch.Tensor:
        qpos = self._sim.qpos0 + noise[:, : sim.NQ]
        state = self._sim.start(qpos, noise[:, sim.NQ :], self._gravity(factors))
        return torch.from_numpy(state).to(self.device)

    def _initial_state(self, num: int) -> torch.Tensor:
        return self._simulated_starts(self._start_noise(num), self._factors[:num])

    def _start_states(self, rows: torch.Tensor | None) -> torch.Tensor:
        # Every row's noise is drawn (the same draws as a full reset); only the rows that reset
        # run MuJoCo's forward pass.
        if rows is None:
            return self._initial_state(self.batch_size[0])
        noise = self._start_noise(self.batch_size[0])
        index = rows.nonzero()[:, 0]
        states = self._state.clone()
        states[index] = self._simulated_starts(noise[index.cpu().numpy()], self._factors[index])
        return states

    def _transition(self, state, action, factors) -> torch.Tensor:
        ctrl = action.double().cpu().numpy()
        state = state.double().cpu().numpy()
        return torch.from_numpy(self._sim.step(state, ctrl, self._gravity(factors))).to(self.device)

    def _reward(self, state, action, next_state, factors) -> torch.Tensor:
        velocity = (next_state[:, 0:1] - state[:, 0:1]) / self._dt
        healthy = is_healthy(self._observe(next_state))
        return goal_velocity_reward(velocity, action, healthy, factors[:, 1:2]).float()

    def _observe(self, state: torch.Tensor) -> torch.Tensor:
        qpos, qvel = state[..., 1 : sim.NQ], state[..., sim.NQ : sim.NQ + sim.NV]
        clip = _C["velocity_clip"]
        return torch.cat([qpos, qvel.clamp(-clip, clip)], dim=-1).float()

    @classmethod
    def is_terminal(cls, observation: torch.Tensor) -> torch.Tensor:
        """Torso height outside (0.8, 2) m or angle outside (-1, 1) rad: bool ``[..., 1]``."""
        return ~is_healthy(observation)

    @classmethod
    def speculate_factors(cls, transitions: TensorDictBase) -> torch.Tensor:
        """Gravity and v_goal ``[..., 2]`` from transitions ``[..., T]`` (see `speculate`)."""
        return speculate_walker_factors(transitions)
