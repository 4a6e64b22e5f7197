"""Speed benchmark: MetaDreamer's real source stepped in worker processes against this process.

One round is one iteration's real batch of `MixedSourceCollector` (R only): an episode of each
of `NUM_TASKS` tasks under a z-conditioned SAC actor, either in this process (the reference,
``real_workers = 1``) or split over `WORKERS` processes by TorchRL's `MultiSyncCollector`
(``real_workers = 2``), whose per-batch costs (syncing the actor and latents, gathering the
rows) are in the round. On the MuJoCo families the simulators dominate the step.

Run: ``.venv/bin/pytest benchmarks/test_real_workers.py --torch-threads 1
--benchmark-json docs/benchmarks/real_workers.json`` (`report.py` renders it).
"""

from __future__ import annotations

from functools import partial

import pytest
import torch

from metadreamer_rl import keys
from metadreamer_rl.collectors import MixedSourceCollector
from metadreamer_rl.data.collection import seeded_worker_env, split_tasks
from metadreamer_rl.families import MetaEnv, PickPlaceEnv, Walker2DEnv
from metadreamer_rl.modules.actor_critic import make_sac_agent

# A sibling in benchmarks/: the report's group name.
from report import REAL_WORKERS_GROUP

NUM_TASKS, LATENT_DIM, WORKERS = 8, 4, 2
ROUNDS, WARMUP_ROUNDS = 5, 1
FAMILIES = [
    pytest.param(Walker2DEnv, id="walker2d"),
    pytest.param(PickPlaceEnv, id="pick_place"),
]


def _collector(env_class: type[MetaEnv], workers: int) -> MixedSourceCollector:
    tasks = env_class.family.sample_uniform(NUM_TASKS, seed=0)
    torch.manual_seed(0)
    actor, _ = make_sac_agent(env_class, latent_dim=LATENT_DIM, hidden_dim=128, num_layers=2)
    real_env = (
        seeded_worker_env(tasks, 1, 0, "cpu")
        if workers == 1
        else [
            partial(seeded_worker_env, part, 1, i, "cpu")
            for i, part in enumerate(split_tasks(tasks, workers))
        ]
    )
    return MixedSourceCollector(
        actor,
        real_env,
        torch.zeros(NUM_TASKS, LATENT_DIM),
        frames_per_batch=NUM_TASKS * env_class.horizon,
        ratios={"R": 1.0},
    )


@pytest.mark.parametrize("env_class", FAMILIES)
@pytest.mark.parametrize("workers", [1, WORKERS], ids=lambda w: f"workers={w}")
def test_real_source_collection(benchmark, env_class: type[MetaEnv], workers: int) -> None:
    # TorchRL's multi-process collectors lower this process's torch threads while they run and
    # raise them on shutdown; restored so that the next subject runs on the threads it was given.
    threads = torch.get_num_threads()
    collector = _collector(env_class, workers)
    frames = collector.frames_per_source["R"]
    benchmark.group = REAL_WORKERS_GROUP
    benchmark.extra_info.update(
        family=env_class.family.name,
        workers=workers,
        num_tasks=NUM_TASKS,
        horizon=env_class.horizon,
        transitions_per_round=frames,
        reference=workers == 1,
    )
    batches = []
    try:
        benchmark.pedantic(
            lambda: batches.append(collector.next()["R"]),
            rounds=ROUNDS,
            warmup_rounds=WARMUP_ROUNDS,
        )
    finally:
        collector.shutdown()
        torch.set_num_threads(threads)
    assert batches[-1].shape == (NUM_TASKS, env_class.horizon)
    assert bool(torch.isfinite(batches[-1][keys.NEXT, keys.OBSERVATION]).all())
