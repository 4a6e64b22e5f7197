"""MuJoCo stepping of a batch of walkers, one `MjModel` per row (gravity differs by row).

The simulator state of a row is ``(qpos [9], qvel [9], qacc_warmstart [9])``, MuJoCo's own
state vector for these three fields (`mujoco.mj_getState`). The warm start seeds the constraint
solver; carrying it makes a step a pure function of the state and reproduces a long-lived
gymnasium env bit for bit. Everything else that could change a step (activations, applied
forces, mocap bodies, plugins) is absent or zero in this model; ``time`` has no effect.
"""

from __future__ import annotations

import copy
from pathlib import Path

import gymnasium.envs.mujoco
import mujoco
import numpy as np

__all__ = ["NQ", "NV", "STATE_DIM", "WalkerSimulator", "load_walker_model"]

_XML = Path(gymnasium.envs.mujoco.__file__).parent / "assets" / "walker2d_v5.xml"
_STATE_SPEC = (
    mujoco.mjtState.mjSTATE_QPOS | mujoco.mjtState.mjSTATE_QVEL | mujoco.mjtState.mjSTATE_WARMSTART
)
NQ = NV = 9
STATE_DIM = NQ + 2 * NV


def load_walker_model() -> mujoco.MjModel:
    """Walker2d-v5's model, read from gymnasium's own asset file."""
    return mujoco.MjModel.from_xml_path(str(_XML))


class WalkerSimulator:
    """Steps ``num`` walkers from float64 states ``[num, 27]``, each with its own gravity.

    Args:
        num: the number of rows.
        frame_skip: MuJoCo steps per env step.
    """

    def __init__(self, num: int, frame_skip: int) -> None:
        base = load_walker_model()
        self.frame_skip = frame_skip
        self.timestep = float(base.opt.timestep)
        self.qpos0 = base.qpos0.copy()
        self._models = [copy.copy(base) for _ in range(num)]
        self._datas = [mujoco.MjData(m) for m in self._models]
        self._gravity = np.full(num, np.nan)

    def _set_gravity(self, gravity: np.ndarray) -> None:
        if np.array_equal(gravity, self._gravity):
            return  # writing 3 floats per row every step costs more than this check
        for model, g in zip(self._models, gravity, strict=True):
            model.opt.gravity[:] = (0.0, 0.0, -float(g))
        self._gravity = np.array(gravity, dtype=np.float64)

    def start(self, qpos: np.ndarray, qvel: np.ndarray, gravity: np.ndarray) -> np.ndarray:
        """States ``[num, 27]`` for start positions and velocities, as gymnasium's reset.

        Gymnasium resets the data (zero warm start and controls) and calls `mujoco.mj_forward`,
        which leaves the acceleration in ``qacc_warmstart``; the same happens here, with only
        the fields `mj_forward` reads zeroed (a full `mj_resetData` costs more than the call).
        """
        self._set_gravity(gravity)
        num = len(self._models)
        out = np.concatenate([qpos, qvel, np.zeros((num, NV))], axis=1)
        for i, (model, data) in enumerate(zip(self._models, self._datas, strict=True)):
            mujoco.mj_setState(model, data, out[i], _STATE_SPEC)
            data.ctrl[:] = 0.0
            mujoco.mj_forward(model, data)
            mujoco.mj_getState(model, data, out[i], _STATE_SPEC)
        return out

    def step(self, state: np.ndarray, ctrl: np.ndarray, gravity: np.ndarray) -> np.ndarray:
        """States ``[num, 27]`` after ``frame_skip`` MuJoCo steps with controls ``[num, 6]``."""
        self._set_gravity(gravity)
        out = np.empty_like(state)
        # A loop over rows: with one model per row there is no single batched MuJoCo call that
        # also returns the warm start (mujoco.rollout does not), and it is no faster here.
        for i, (model, data) in enumerate(zip(self._models, self._datas, strict=True)):
            mujoco.mj_setState(model, data, state[i], _STATE_SPEC)
            data.ctrl[:] = ctrl[i]
            mujoco.mj_step(model, data, nstep=self.frame_skip)
            mujoco.mj_getState(model, data, out[i], _STATE_SPEC)
        return out
