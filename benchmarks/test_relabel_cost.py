"""Speed benchmark: an iteration's policy phase against the size of the real replay.

Under the online protocol every real transition SAC trains on carries the label encoder's
online z. Labelling used to build a labelled copy of every stored transition each iteration
(16-19 us a transition: about 20 s an iteration at 1.3M Walker-2D transitions); it now labels
the drawn batches from their episodes' prefixes (`metadreamer_rl.modules.relabel`). Timed:
`prepare_policy_data` of a default Walker-2D R8I8 trainer (drawing and labelling the
iteration's 250 real batches), at the replay sizes of the Walker comparison's first
iteration (40k) and last (1.3M). The replay is filled with copies of the trainer's own random
Walker-2D episodes (each task's stream repeated, so every episode keeps its start): as they
are ("falling",
about 20 steps each, as the documented Walker runs' episodes were) or renumbered into
1000-step episodes ("upright", a walker that stays up to the horizon). The reference is the
iteration's 250 SAC updates, which the replay's size does not touch: the report sets each
labelling beside them, as the policy phase of an iteration.

Labelling encodes each drawn episode's prefix once, so its cost follows the drawn episodes:
with 20-step episodes the 64,000 independent draws of an iteration would meet about 38,000
distinct episodes at 1.3M stored, against the 2,000 that 40k holds. Walker-2D's run defaults
therefore draw an iteration's batches from at most 2048 episodes (`label_episodes`), which
the trainer here inherits.
"""

from __future__ import annotations

import functools

import pytest
import torch

from metadreamer_rl import keys
from metadreamer_rl.experiments import MetaDreamerRunConfig
from metadreamer_rl.modules.relabel import episode_codes, sample_labelable

# A sibling in benchmarks/: the report's group name.
from report import RELABEL_GROUP

SIZES = (40_000, 1_300_000)
EPISODES = ("falling", "upright")
UPRIGHT_LENGTH = 1000  # Walker-2D's horizon
ROUNDS, UPDATE_ROUNDS, WARMUP_ROUNDS = 9, 5, 1


@functools.cache
def _trainer(stored: int, episodes_kind: str = "falling"):
    config = MetaDreamerRunConfig.for_family(
        "walker2d",
        variant="R8I8",
        # Room for 1.3M transitions over 8 tasks; a cheap pretraining (not timed).
        loop={"iterations": 170, "encoder_pretrain_steps": 1},
    )
    trainer = config.make_trainer()
    trainer.pretrain()
    replay = trainer.replay
    per_task = -(-stored // len(replay.task_ids))
    streams = []
    for task in replay.task_ids:  # copies of each task's own episodes, in order
        episodes = replay.transitions(task)
        stream = torch.cat([episodes] * -(-per_task // len(episodes)))[:per_task]
        if episodes_kind == "upright":  # the same transitions, counted as 1000-step episodes
            steps = stream.get(keys.STEP_COUNT)
            count = torch.arange(len(stream)).reshape(steps.shape) % UPRIGHT_LENGTH
            stream.set(keys.STEP_COUNT, count.to(steps.dtype))
        streams.append(stream)
    replay.clear(replay.task_ids)
    replay.extend(torch.cat(streams))
    return trainer


def _episodes_met(trainer) -> int:
    """Distinct episodes of one iteration's draws: the prefixes labelling encodes."""
    c = trainer.config
    rows, positions = sample_labelable(
        trainer.replay, c.policy_updates_per_iteration * c.batch_size, max_episodes=c.label_episodes
    )
    starts = trainer.replay.episode_starts(rows, positions)
    return len(torch.unique(episode_codes(trainer.replay, rows, starts)))


def _updates(trainer) -> None:
    for _ in range(trainer.config.policy_updates_per_iteration):
        trainer.policy_update()


@pytest.mark.parametrize("stored", SIZES, ids=lambda n: f"{n // 1000}k")
@pytest.mark.parametrize("episodes", EPISODES)
def test_labelling_against_replay_size(benchmark, episodes: str, stored: int) -> None:
    trainer = _trainer(stored, episodes)
    benchmark.group = RELABEL_GROUP
    benchmark.extra_info.update(
        subject="labelling", episodes=episodes, stored=len(trainer.replay), reference=False
    )
    torch.manual_seed(0)
    benchmark.pedantic(trainer.prepare_policy_data, rounds=ROUNDS, warmup_rounds=WARMUP_ROUNDS)
    benchmark.extra_info["episodes_labelled"] = _episodes_met(trainer)
    assert len(trainer.replay) == stored
    assert len(list(trainer._online_batches)) == trainer.config.policy_updates_per_iteration


def test_the_iterations_sac_updates(benchmark) -> None:
    """The reference: what the same iteration's SAC updates take (not the replay's size)."""
    trainer = _trainer(SIZES[0])
    trainer.prepare_policy_data()
    benchmark.group = RELABEL_GROUP
    benchmark.extra_info.update(
        subject="sac_updates",
        updates=trainer.config.policy_updates_per_iteration,
        batch_size=trainer.config.batch_size,
        reference=True,
    )
    torch.manual_seed(0)

    def fresh_batches() -> tuple[tuple, dict]:  # each round's own batches, drawn untimed
        trainer.prepare_policy_data()
        return (trainer,), {}

    benchmark.pedantic(
        _updates, setup=fresh_batches, rounds=UPDATE_ROUNDS, warmup_rounds=WARMUP_ROUNDS
    )
