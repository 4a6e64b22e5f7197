"""Speed benchmark: MetaDreamer's real source stepped in worker processes against this process.

One round is one iteration's real batch of `MixedSourceCollector` (R only): an episode of each
of `NUM_TASKS` tasks under a z-conditioned SAC actor, either in this process (the reference,
``real_workers = 1``) or split over `WORKERS` processes by TorchRL's `MultiSyncCollector`
(``real_workers = 2``), whose per-batch costs (syncing the actor and latents, gathering the
rows) are in the round. The rows act on a fixed latent per task, or on the online posterior
(`OnlinePosterior` here, `PolicyPosterior` in the workers, whose batch is then relabelled here
for the next latents). On the MuJoCo families the simulators dominate the step.

Run: ``.venv/bin/pytest benchmarks/test_real_workers.py --torch-threads 1
--benchmark-json docs/benchmarks/real_workers.json`` (`report.py` renders it).
"""

from __future__ import annotations

from functools import partial

import pytest
import torch

from metadreamer_rl import keys
from metadreamer_rl.algorithms import EncoderDecoderConfig
from metadreamer_rl.collectors import MixedSourceCollector, OnlinePosterior, PolicyPosterior
from metadreamer_rl.data.collection import seeded_worker_env, split_tasks
from metadreamer_rl.families import MetaEnv, PickPlaceEnv, Walker2DEnv
from metadreamer_rl.modules import make_context_encoder
from metadreamer_rl.modules.actor_critic import make_sac_agent

# A sibling in benchmarks/: the report's group name.
from report import REAL_WORKERS_GROUP

NUM_TASKS, LATENT_DIM, WORKERS = 8, 4, 2
# What the rows act on: a fixed z per task, or the online posterior of a GRU encoder.
LATENTS = ["fixed", "online"]
ROUNDS, WARMUP_ROUNDS = 5, 1
FAMILIES = [
    pytest.param(Walker2DEnv, id="walker2d"),
    pytest.param(PickPlaceEnv, id="pick_place"),
]


def _online_posterior(env_class: type[MetaEnv], workers: int) -> OnlinePosterior | PolicyPosterior:
    """The encoder-decoder defaults' online posterior: an env transform, or the workers' twin."""
    config = EncoderDecoderConfig()
    encoder = make_context_encoder(
        config.encoder,
        observation_dim=env_class.state_dim,
        action_dim=env_class.action_dim,
        latent_dim=LATENT_DIM,
        hidden_dim=config.encoder_hidden_dim,
    )
    posterior = OnlinePosterior if workers == 1 else PolicyPosterior
    return posterior(encoder, context_steps=config.context_length)


def _collector(env_class: type[MetaEnv], workers: int, latents: str) -> MixedSourceCollector:
    tasks = env_class.family.sample_uniform(NUM_TASKS, seed=0)
    torch.manual_seed(0)
    actor, _ = make_sac_agent(env_class, latent_dim=LATENT_DIM, hidden_dim=128, num_layers=2)
    provider = _online_posterior(env_class, workers) if latents == "online" else None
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
        real_latent_provider=provider,
        frames_per_batch=NUM_TASKS * env_class.horizon,
        ratios={"R": 1.0},
    )


@pytest.mark.parametrize("env_class", FAMILIES)
@pytest.mark.parametrize("latents", LATENTS)
@pytest.mark.parametrize("workers", [1, WORKERS], ids=lambda w: f"workers={w}")
def test_real_source_collection(
    benchmark, env_class: type[MetaEnv], latents: str, workers: int
) -> None:
    # TorchRL's multi-process collectors lower this process's torch threads while they run and
    # raise them on shutdown; restored so that the next subject runs on the threads it was given.
    threads = torch.get_num_threads()
    collector = _collector(env_class, workers, latents)
    frames = collector.frames_per_source["R"]
    benchmark.group = REAL_WORKERS_GROUP
    benchmark.extra_info.update(
        family=env_class.family.name,
        workers=workers,
        latents=latents,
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
