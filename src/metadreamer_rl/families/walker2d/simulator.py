"""MuJoCo stepping of a batch of walkers, one `MjModel` per row (gravity differs by row).

The simulator state of a row is ``(qpos [9], qvel [9], qacc_warmstart [9])``, MuJoCo's own
state vector for these three fields (`mujoco.mj_getState`). The warm start seeds the constraint
solver; carrying it makes a step a pure function of the state and reproduces a long-lived
gymnasium env bit for bit. Everything else that could change a step (activations, applied
forces, mocap bodies, plugins) is absent or zero in this model; ``time`` has no effect.
"""

from __future__ import annotations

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

    One MuJoCo model and one data serve every row: a row's step writes its gravity into the
    model and its whole state (qpos, qvel, warm start) into the data, so nothing carries over
    between rows, and memory does not grow with the batch (a model per row took about 1 MB).

    Args:
        num: the number of rows (kept for the callers; any batch size steps).
        frame_skip: MuJoCo steps per env step.
    """

    def __init__(self, num: int, frame_skip: int) -> None:
        self._model = load_walker_model()
        self._data = mujoco.MjData(self._model)
        self.frame_skip = frame_skip
        self.timestep = float(self._model.opt.timestep)
        self.qpos0 = self._model.qpos0.copy()

    def start(self, qpos: np.ndarray, qvel: np.ndarray, gravity: np.ndarray) -> np.ndarray:
        """States ``[num, 27]`` for start positions and velocities, as gymnasium's reset.

        Gymnasium resets the data (zero warm start and controls) and calls `mujoco.mj_forward`,
        which leaves the acceleration in ``qacc_warmstart``; the same happens here, with only
        the fields `mj_forward` reads zeroed (a full `mj_resetData` costs more than the call).
        """
        model, data = self._model, self._data
        out = np.concatenate([qpos, qvel, np.zeros((len(qpos), NV))], axis=1)
        for i in range(len(out)):
            model.opt.gravity[2] = -float(gravity[i])
            mujoco.mj_setState(model, data, out[i], _STATE_SPEC)
            data.ctrl[:] = 0.0
            mujoco.mj_forward(model, data)
            mujoco.mj_getState(model, data, out[i], _STATE_SPEC)
        return out

    def step(self, state: np.ndarray, ctrl: np.ndarray, gravity: np.ndarray) -> np.ndarray:
        """States ``[num, 27]`` after ``frame_skip`` MuJoCo steps with controls ``[num, 6]``."""
        model, data = self._model, self._data
        out = np.empty_like(state)
        # A loop over rows: no batched MuJoCo call also returns the warm start
        # (mujoco.rollout does not), and it is no faster here.
        for i in range(len(state)):
            model.opt.gravity[2] = -float(gravity[i])
            mujoco.mj_setState(model, data, state[i], _STATE_SPEC)
            data.ctrl[:] = ctrl[i]
            mujoco.mj_step(model, data, nstep=self.frame_skip)
            mujoco.mj_getState(model, data, out[i], _STATE_SPEC)
        return out
