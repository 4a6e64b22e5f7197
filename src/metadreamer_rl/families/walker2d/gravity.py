"""Walker-2D gravity speculator: gravity from free-flight transitions (for SFI).

The paper leaves gravity out of the Walker-2D SFI error; this is an addition. Joint torques,
joint damping and joint limits are internal forces, so while no part of the walker touches the
ground its centre of mass falls with exactly the gravitational acceleration. Each transition
with no contact at either end (and no clipped velocity in the observations) therefore gives
``g = -(v_com_z' - v_com_z) / dt``, with the centre-of-mass velocity computed from the observed
joint positions and velocities by MuJoCo's kinematics. Episodes start in the air (the feet a
few centimetres above the floor), so every episode's first steps qualify; the estimate is the
median over them, or the family default where a task shows none.
"""

from __future__ import annotations

import functools

import mujoco
import numpy as np
import torch
from tensordict import TensorDictBase

from metadreamer_rl import keys
from metadreamer_rl.families.walker2d.simulator import NQ, load_walker_model
from metadreamer_rl.families.walker2d.task import WALKER2D

__all__ = ["speculate_gravity"]

_C = WALKER2D.constants


@functools.cache
def _kinematics() -> tuple[mujoco.MjModel, mujoco.MjData]:
    model = load_walker_model()
    return model, mujoco.MjData(model)


def _com_velocity_and_free(observation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertical centre-of-mass velocity ``[N]`` and no-contact flags ``[N]`` of observations."""
    model, data = _kinematics()
    velocity = np.empty(len(observation))
    free = np.empty(len(observation), dtype=bool)
    for i, obs in enumerate(observation):
        data.qpos[0] = 0.0  # the root x is not observed and moves nothing else
        data.qpos[1:], data.qvel[:] = obs[: NQ - 1], obs[NQ - 1 :]
        mujoco.mj_forward(model, data)
        mujoco.mj_subtreeVel(model, data)
        velocity[i] = data.subtree_linvel[0, 2]
        free[i] = data.ncon == 0
    return velocity, free


def speculate_gravity(transitions: TensorDictBase) -> torch.Tensor:
    """Gravity ``[...]`` (m/s^2) of each task from its transitions ``[..., T]``.

    Reads ``"observation"`` and ``("next", "observation")``.
    """
    obs = transitions.get(keys.OBSERVATION)
    next_obs = transitions.get((keys.NEXT, keys.OBSERVATION))
    lead, width = obs.shape[:-2], obs.shape[-1]
    pair = torch.stack([obs, next_obs]).double().cpu().numpy().reshape(-1, width)
    velocity, free = _com_velocity_and_free(pair)
    velocity, free = velocity.reshape(2, -1), free.reshape(2, -1)
    unclipped = (np.abs(pair[:, NQ - 1 :]) < _C["velocity_clip"]).all(-1).reshape(2, -1)
    valid = (free & unclipped).all(0)
    model, _ = _kinematics()
    dt = float(model.opt.timestep) * _C["frame_skip"]
    estimate = torch.from_numpy(np.where(valid, -(velocity[1] - velocity[0]) / dt, np.nan))
    # nanmedian gives NaN for a task with no free-flight transition: the default stands in.
    gravity = estimate.reshape(*lead, obs.shape[-2]).nanmedian(-1).values
    factor = WALKER2D.factors[0]
    gravity = torch.where(gravity.isnan(), factor.default_value, gravity)
    return gravity.clamp(factor.physical_low, factor.physical_high).to(obs.device)
