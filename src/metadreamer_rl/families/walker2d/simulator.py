"""MuJoCo stepping of a batch of walkers, one gravity per row, optionally on several threads.

The simulator state of a row is ``(qpos [9], qvel [9], qacc_warmstart [9])``, MuJoCo's own
state vector for these three fields (`mujoco.mj_getState`). The warm start seeds the constraint
solver; carrying it makes a step a pure function of the state and reproduces a long-lived
gymnasium env bit for bit. Everything else that could change a step (activations, applied
forces, mocap bodies, plugins) is absent or zero in this model; ``time`` has no effect.
"""

from __future__ import annotations

import itertools
from concurrent.futures import ThreadPoolExecutor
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
    """Steps walkers from float64 states ``[num, 27]``, each row with its own gravity.

    Each thread owns one MuJoCo model and data and steps a contiguous share of the rows; a
    row's step writes its gravity into the model and its whole state (qpos, qvel, warm start)
    into the data, so nothing carries over between rows, memory does not grow with the batch
    (a model per row took about 1 MB), and the result does not depend on ``threads``.

    Args:
        num: the number of rows (kept for the callers; any batch size steps).
        frame_skip: MuJoCo steps per env step.
        threads: threads that step rows in parallel. MuJoCo releases Python's GIL inside
            ``mj_step``, so threads scale with free cores; 1 steps in the caller's thread.
    """

    def __init__(self, num: int, frame_skip: int, *, threads: int = 1) -> None:
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise ValueError(f"threads must be a positive int, got {threads!r}")
        models = [load_walker_model() for _ in range(threads)]
        self._worlds = [(model, mujoco.MjData(model)) for model in models]
        self._pool: ThreadPoolExecutor | None = None  # started at the first threaded call
        self.threads = threads
        self.frame_skip = frame_skip
        self.timestep = float(models[0].opt.timestep)
        self.qpos0 = models[0].qpos0.copy()

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_pool": None}  # threads do not pickle; a copy starts its own

    def _rows(self, num: int, step_rows) -> None:
        """Calls ``step_rows(model, data, rows)`` on every thread's share of ``num`` rows."""
        parts = min(self.threads, num)
        if parts <= 1:  # no share to hand out: the caller's thread steps them all
            step_rows(*self._worlds[0], range(num))
            return
        bounds = [num * k // parts for k in range(parts + 1)]
        shares = [range(a, b) for a, b in itertools.pairwise(bounds)]
        if self._pool is None:
            self._pool = ThreadPoolExecutor(self.threads - 1, thread_name_prefix="walker")
        futures = [
            self._pool.submit(step_rows, *world, rows)
            for world, rows in zip(self._worlds[1:], shares[1:], strict=False)
        ]
        step_rows(*self._worlds[0], shares[0])  # the caller's thread takes the first share
        for future in futures:
            future.result()

    def start(self, qpos: np.ndarray, qvel: np.ndarray, gravity: np.ndarray) -> np.ndarray:
        """States ``[num, 27]`` for start positions and velocities, as gymnasium's reset.

        Gymnasium resets the data (zero warm start and controls) and calls `mujoco.mj_forward`,
        which leaves the acceleration in ``qacc_warmstart``; the same happens here, with only
        the fields `mj_forward` reads zeroed (a full `mj_resetData` costs more than the call).
        """
        out = np.concatenate([qpos, qvel, np.zeros((len(qpos), NV))], axis=1)

        def start_rows(model: mujoco.MjModel, data: mujoco.MjData, rows: range) -> None:
            for i in rows:
                model.opt.gravity[2] = -float(gravity[i])
                mujoco.mj_setState(model, data, out[i], _STATE_SPEC)
                data.ctrl[:] = 0.0
                mujoco.mj_forward(model, data)
                mujoco.mj_getState(model, data, out[i], _STATE_SPEC)

        self._rows(len(out), start_rows)
        return out

    def step(self, state: np.ndarray, ctrl: np.ndarray, gravity: np.ndarray) -> np.ndarray:
        """States ``[num, 27]`` after ``frame_skip`` MuJoCo steps with controls ``[num, 6]``."""
        out = np.empty_like(state)
        frame_skip = self.frame_skip

        # A loop over rows: no batched MuJoCo call also returns the warm start
        # (mujoco.rollout does not).
        def step_rows(model: mujoco.MjModel, data: mujoco.MjData, rows: range) -> None:
            for i in rows:
                model.opt.gravity[2] = -float(gravity[i])
                mujoco.mj_setState(model, data, state[i], _STATE_SPEC)
                data.ctrl[:] = ctrl[i]
                mujoco.mj_step(model, data, nstep=frame_skip)
                mujoco.mj_getState(model, data, out[i], _STATE_SPEC)

        self._rows(len(state), step_rows)
        return out
