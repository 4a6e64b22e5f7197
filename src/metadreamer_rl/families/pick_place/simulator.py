"""One Meta-World pick-place-v3 instance driven as a function of a flat state vector.

The simulator state of a row is ``[observation (39) | MuJoCo state | episode constants]``:
- the observation as Meta-World returned it (its frame stack needs the previous frame, and its
  positions come from MjData's derived quantities, so it is kept rather than recomputed);
- the MuJoCo state that `mj_step` reads: time, qpos, qvel, act, the solver's warm start, ctrl,
  the active equality constraints and the mocap pose (Meta-World never applies external forces,
  so ``qfrc_applied``/``xfrc_applied`` stay zero and are left out);
- what Meta-World's reward keeps from the reset: the object start and the gripper centre.

`step_state` writes all of it into the instance before calling Meta-World's own ``step``, so a
transition depends only on its inputs and one instance can serve every row. Meta-World's
``init_left_pad``/``init_right_pad`` are views of MjData's live pad positions (gymnasium's
``get_body_com`` returns ``xpos`` itself), so its reward reads the current pads; they are left
as they are, which keeps that behaviour.
"""

from __future__ import annotations

import pickle

import mujoco
import numpy as np
from metaworld.env_dict import ALL_V3_ENVIRONMENTS
from metaworld.types import Task

from metadreamer_rl.families.pick_place.start import check_reset_terminates

__all__ = [
    "ENV_NAME",
    "OBJECT_START",
    "OBSERVATION_DIM",
    "STATE_DIM",
    "make_instance",
    "reset_state",
    "step_state",
]

ENV_NAME = "pick-place-v3"
OBSERVATION_DIM = 39
_FRAME_DIM = 18  # one frame of Meta-World's two-frame stack

_S = mujoco.mjtState
_MUJOCO_STATE = (
    _S.mjSTATE_TIME
    | _S.mjSTATE_PHYSICS  # qpos, qvel, act
    | _S.mjSTATE_WARMSTART
    | _S.mjSTATE_CTRL
    | _S.mjSTATE_EQ_ACTIVE
    | _S.mjSTATE_MOCAP_POS
    | _S.mjSTATE_MOCAP_QUAT
    | _S.mjSTATE_USERDATA
    | _S.mjSTATE_PLUGIN
)
# Sizes of pick-place-v3's model (nq=16, nv=15, nu=2, neq=1, one mocap body); checked against
# MuJoCo's own count when an instance is built.
_MUJOCO_DIM = 1 + 16 + 15 + 15 + 2 + 1 + 3 + 4
_CONSTANT_DIM = 6  # object start, gripper centre at reset
STATE_DIM = OBSERVATION_DIM + _MUJOCO_DIM + _CONSTANT_DIM

_MUJOCO = slice(OBSERVATION_DIM, OBSERVATION_DIM + _MUJOCO_DIM)
# Where a state holds its object start (x, y, z).
OBJECT_START = slice(_MUJOCO.stop, _MUJOCO.stop + 3)
_TCP_START = slice(_MUJOCO.stop + 3, _MUJOCO.stop + 6)


def make_instance():
    """A pick-place-v3 instance with the goal hidden (``partially_observable``, its default).

    Each instance is set to one observability only: Meta-World fails when it is toggled twice.
    """
    instance = ALL_V3_ENVIRONMENTS[ENV_NAME]()
    size = mujoco.mj_stateSize(instance.model, _MUJOCO_STATE)
    if size != _MUJOCO_DIM:
        raise RuntimeError(f"{ENV_NAME}: MuJoCo state has {size} values, expected {_MUJOCO_DIM}")
    return instance


def _set_task(instance, rand_vec: np.ndarray) -> None:
    """Fixes the object start and goal through Meta-World's task mechanism."""
    data = {"env_cls": type(instance), "rand_vec": rand_vec, "partially_observable": True}
    instance.set_task(Task(env_name=ENV_NAME, data=pickle.dumps(data)))


def _read(instance, observation: np.ndarray) -> np.ndarray:
    mujoco_state = np.empty(_MUJOCO_DIM)
    mujoco.mj_getState(instance.model, instance.data, mujoco_state, _MUJOCO_STATE)
    return np.concatenate(
        [observation, mujoco_state, instance.obj_init_pos, instance.init_tcp]
    ).astype(np.float64)


def reset_state(instance, rand_vec: np.ndarray) -> np.ndarray:
    """Meta-World's reset for the task vector ``rand_vec``: the start state ``[STATE_DIM]``.

    Raises ValueError, before resetting, where Meta-World's reset would never return.
    """
    check_reset_terminates(rand_vec)
    _set_task(instance, rand_vec)
    observation, _ = instance.reset()
    return _read(instance, observation)


def step_state(
    instance, state: np.ndarray, goal: np.ndarray, action: np.ndarray
) -> tuple[np.ndarray, float]:
    """Meta-World's step from ``state`` toward ``goal`` ``(x, y, z)``: next state and reward."""
    mujoco.mj_setState(instance.model, instance.data, state[_MUJOCO], _MUJOCO_STATE)
    instance._prev_obs = state[:_FRAME_DIM].copy()
    instance.obj_init_pos = state[OBJECT_START].copy()
    instance.init_tcp = state[_TCP_START].copy()
    instance._target_pos = goal
    # The horizon is the MetaEnv's; Meta-World's own path counter would refuse step 501.
    instance.curr_path_length = 0
    observation, reward, _, _, _ = instance.step(action)
    return _read(instance, observation), float(reward)
