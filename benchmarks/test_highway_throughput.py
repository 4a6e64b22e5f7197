"""Speed benchmark: the batched Highway-Merging simulator against its highway-env reference.

Transitions per second of `HighwayMergeV0Env` / `HighwayMergeV1Env` at B = 1, 64, 1024, stepped
as a TorchRL collector does (`test_env_throughput._run_round`), next to the highway-env backend
(`reference.py`, one scenario, gymnasium API) measured in the same run. Target: at least 1000x
the reference's transitions/s at B = 1024, asserted by the last test of this file.

Run: ``.venv/bin/pytest benchmarks/test_highway_throughput.py --torch-threads 1
--benchmark-json docs/benchmarks/highway_throughput.json`` (`report.py` renders it).
"""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
import torch

from metadreamer_rl import keys
from metadreamer_rl.families import HighwayMergeV0Env, HighwayMergeV1Env, MetaEnv
from metadreamer_rl.families.highway_merge.reference import REFERENCE_ID

# Sibling in benchmarks/: the env-throughput suite's timed round (a collector's step loop).
from test_env_throughput import _run_gym_round, _run_round

GROUP = "highway_throughput"
BATCH_SIZES = (1, 64, 1024)
STEPS_PER_ROUND = 20  # one horizon of batched env.step calls per timed round
REFERENCE_STEPS_PER_ROUND = 20  # highway-env steps per timed round (about a second)
ROUNDS, WARMUP_ROUNDS = 5, 1
TARGET_BATCH, TARGET_RATIO = 1024, 1000.0

_RATES: dict[tuple[str, int], float] = {}  # (env, B) -> transitions/s, for the target test


def _record(benchmark, env: str, batch_size: int, transitions_per_round: int) -> None:
    if benchmark.stats is not None:  # None under --benchmark-disable
        _RATES[env, batch_size] = transitions_per_round / benchmark.stats.stats.median


@pytest.mark.parametrize("batch_size", BATCH_SIZES, ids=lambda b: f"B{b}")
@pytest.mark.parametrize(
    "env_cls", [HighwayMergeV0Env, HighwayMergeV1Env], ids=lambda c: c.__name__
)
def test_batched_highway_throughput(benchmark, env_cls: type[MetaEnv], batch_size: int) -> None:
    env = env_cls(env_cls.family.sample_uniform(batch_size, seed=0), seed=0)
    torch.manual_seed(0)
    state = {"td": env.reset(), "actions": env.action_spec.rand(torch.Size([STEPS_PER_ROUND]))}

    benchmark.group = GROUP
    benchmark.extra_info.update(
        env=env_cls.__name__,
        family=env_cls.family.name,
        batch_size=batch_size,
        api="step_and_maybe_reset",
        env_steps_per_round=STEPS_PER_ROUND,
        transitions_per_round=STEPS_PER_ROUND * batch_size,
    )
    benchmark.pedantic(
        _run_round, setup=lambda: ((env, state), {}), rounds=ROUNDS, warmup_rounds=WARMUP_ROUNDS
    )
    _record(benchmark, env_cls.__name__, batch_size, STEPS_PER_ROUND * batch_size)

    td = state["td"]
    assert td[keys.OBSERVATION].shape == (batch_size, env_cls.state_dim)
    assert bool(torch.isfinite(td[keys.OBSERVATION]).all())


@pytest.mark.parametrize("version", ["v0", "v1"])
def test_reference_highway_env_throughput(benchmark, version: str) -> None:
    env = gymnasium.make(REFERENCE_ID, config={"version": version})
    env.reset(seed=0)
    family = {"v0": HighwayMergeV0Env, "v1": HighwayMergeV1Env}[version].family
    actions = np.random.default_rng(0).integers(0, 5, REFERENCE_STEPS_PER_ROUND).tolist()

    benchmark.group = GROUP
    benchmark.extra_info.update(
        env=f"highway-env reference {version}",
        family=family.name,
        batch_size=1,
        api="gymnasium.make(REFERENCE_ID).step",
        env_steps_per_round=REFERENCE_STEPS_PER_ROUND,
        transitions_per_round=REFERENCE_STEPS_PER_ROUND,
        reference=True,
    )
    benchmark.pedantic(
        _run_gym_round, args=(env, actions), rounds=ROUNDS, warmup_rounds=WARMUP_ROUNDS
    )
    _record(benchmark, f"reference {version}", 1, REFERENCE_STEPS_PER_ROUND)
    env.close()


@pytest.mark.parametrize(
    ("env_cls", "version"), [(HighwayMergeV0Env, "v0"), (HighwayMergeV1Env, "v1")]
)
def test_speedup_target(env_cls: type[MetaEnv], version: str) -> None:
    """The batched env at B = 1024 reaches 1000x the reference's transitions/s (same run)."""
    batched = _RATES.get((env_cls.__name__, TARGET_BATCH))
    reference = _RATES.get((f"reference {version}", 1))
    if batched is None or reference is None:
        pytest.skip("needs both timed benchmarks of this run (not --benchmark-disable, not -k)")
    ratios = {b: _RATES[env_cls.__name__, b] / reference for b in BATCH_SIZES}
    print(
        f"\n{env_cls.__name__} vs highway-env {version}: "
        + ", ".join(f"B={b}: {r:.1f}x" for b, r in ratios.items())
        + f" (reference {reference:.1f} transitions/s)"
    )
    assert ratios[TARGET_BATCH] >= TARGET_RATIO, (
        f"{env_cls.__name__} at B={TARGET_BATCH}: {ratios[TARGET_BATCH]:.0f}x the reference, "
        f"target {TARGET_RATIO:.0f}x"
    )
