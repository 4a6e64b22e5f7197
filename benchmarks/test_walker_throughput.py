"""Speed benchmark: the batched Walker-2D env against one gymnasium `Walker2d-v5`.

Transitions per second of `Walker2DEnv` at B = 1, 16, 64, stepped as a TorchRL collector does
(`test_env_throughput._run_round`), next to gymnasium's `Walker2d-v5` (one env, gymnasium API)
measured in the same run, and at B = 64 with the rows stepped on two threads
(``simulator_threads=2``). Goal: at least 3x the single env's transitions/s at B = 64; the
report gives the verdict (MuJoCo's step dominates both, so this is not asserted). Beside them,
MuJoCo alone: ``mj_step`` for ``frame_skip`` steps on one model and data with no env code
around it, the most one thread can step exact Walker2d-v5 dynamics, whatever the wrapper.

Run: ``.venv/bin/pytest benchmarks/test_walker_throughput.py --torch-threads 1
--benchmark-json docs/benchmarks/walker_throughput.json`` (`report.py` renders it).
"""

from __future__ import annotations

import gymnasium
import mujoco
import numpy as np
import pytest
import torch

from metadreamer_rl import keys
from metadreamer_rl.families import Walker2DEnv
from metadreamer_rl.families.walker2d import WALKER2D
from metadreamer_rl.families.walker2d.simulator import load_walker_model

# Sibling in benchmarks/: the env-throughput suite's timed rounds.
from test_env_throughput import _run_gym_round, _run_round

GROUP = "walker_throughput"
FRAME_SKIP = int(WALKER2D.constants["frame_skip"])
# The family's health limits, read as floats: `is_healthy` works on tensors, too slow here.
Z_LOW, Z_HIGH, ANGLE_LOW, ANGLE_HIGH = (
    float(WALKER2D.constants[name])
    for name in ("healthy_z_low", "healthy_z_high", "healthy_angle_low", "healthy_angle_high")
)
BATCH_SIZES = (1, 16, 64)
THREADS = 2  # simulator threads of the threaded subject at B = 64: one per core here
STEPS_PER_ROUND = 50  # batched env.step calls per timed round
GYM_STEPS_PER_ROUND = 1000  # single-env gymnasium steps per timed round
ROUNDS, WARMUP_ROUNDS = 5, 1


@pytest.mark.parametrize(
    ("batch_size", "threads"),
    [*((b, 1) for b in BATCH_SIZES), (BATCH_SIZES[-1], THREADS)],
    ids=lambda v: str(v),
)
def test_batched_walker_throughput(benchmark, batch_size: int, threads: int) -> None:
    tasks = Walker2DEnv.family.sample_uniform(batch_size, seed=0)
    env = Walker2DEnv(tasks, seed=0, simulator_threads=threads)
    torch.manual_seed(0)
    state = {"td": env.reset(), "actions": env.action_spec.rand(torch.Size([STEPS_PER_ROUND]))}
    benchmark.group = GROUP
    benchmark.extra_info.update(
        env="Walker2DEnv" if threads == 1 else f"Walker2DEnv ({threads} simulator threads)",
        family="walker2d",
        batch_size=batch_size,
        threads=threads,
        api="step_and_maybe_reset",
        env_steps_per_round=STEPS_PER_ROUND,
        transitions_per_round=STEPS_PER_ROUND * batch_size,
    )
    benchmark.pedantic(
        _run_round, setup=lambda: ((env, state), {}), rounds=ROUNDS, warmup_rounds=WARMUP_ROUNDS
    )
    assert bool(torch.isfinite(state["td"][keys.OBSERVATION]).all())


def _describe_single(benchmark, env: str, api: str, *, reference: bool = False) -> None:
    """The report's fields for a one-walker subject stepped `GYM_STEPS_PER_ROUND` times."""
    benchmark.group = GROUP
    benchmark.extra_info.update(
        env=env,
        family="walker2d",
        batch_size=1,
        api=api,
        env_steps_per_round=GYM_STEPS_PER_ROUND,
        transitions_per_round=GYM_STEPS_PER_ROUND,
        reference=reference,
    )


def test_gymnasium_walker_throughput(benchmark) -> None:
    env = gymnasium.make("Walker2d-v5")
    env.reset(seed=0)
    env.action_space.seed(0)
    actions = [env.action_space.sample() for _ in range(GYM_STEPS_PER_ROUND)]
    _describe_single(
        benchmark, "gymnasium Walker2d-v5", "gymnasium.make('Walker2d-v5').step", reference=True
    )
    benchmark.pedantic(
        _run_gym_round, args=(env, actions), rounds=ROUNDS, warmup_rounds=WARMUP_ROUNDS
    )
    env.close()


def _run_mujoco_round(model: mujoco.MjModel, data: mujoco.MjData, controls: np.ndarray) -> None:
    """``len(controls)`` env steps of bare MuJoCo: ``frame_skip`` ``mj_step`` calls each."""
    for ctrl in controls:
        data.ctrl[:] = ctrl
        mujoco.mj_step(model, data, nstep=FRAME_SKIP)
        height, angle = data.qpos[1], data.qpos[2]
        if not (Z_LOW < height < Z_HIGH and ANGLE_LOW < angle < ANGLE_HIGH):  # v5's health rule
            mujoco.mj_resetData(model, data)


def test_bare_mujoco_walker_ceiling(benchmark) -> None:
    model = load_walker_model()
    data = mujoco.MjData(model)
    controls = np.random.default_rng(0).uniform(-1, 1, (GYM_STEPS_PER_ROUND, model.nu))
    _describe_single(
        benchmark, "MuJoCo alone (mj_step x frame_skip)", "mujoco.mj_step(model, data, nstep)"
    )
    benchmark.pedantic(
        _run_mujoco_round,
        args=(model, data, controls),
        rounds=ROUNDS,
        warmup_rounds=WARMUP_ROUNDS,
    )
