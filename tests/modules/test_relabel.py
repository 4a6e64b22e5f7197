"""Labels at sample time: the online z of drawn transitions, from their episodes' prefixes.

The reference labels come from the encoder called directly on each whole episode's first L
tuples of a replay that has wrapped around (its oldest episode lost its start).
"""

from __future__ import annotations

import pytest
import torch

from metadreamer_rl import keys
from metadreamer_rl.data import TaskReplay, collect_transitions
from metadreamer_rl.families.navigation2d import NAVIGATION2D
from metadreamer_rl.modules import make_context_encoder
from metadreamer_rl.modules.relabel import online_labelled, sample_labelable

L = 6
HORIZON = 100  # Navigation-2D's
CAPACITY = 250  # three episodes stored in it: the first loses its first 50 transitions


@pytest.fixture(scope="module")
def replay() -> TaskReplay:
    replay = TaskReplay(capacity_per_task=CAPACITY, context_length=L)
    replay.extend(collect_transitions(NAVIGATION2D.grid([2, 1]), rollouts_per_task=3, seed=0))
    return replay


@pytest.fixture(scope="module")
def encoder():
    torch.manual_seed(0)
    return make_context_encoder("gru", observation_dim=2, action_dim=2, latent_dim=3)


def _reference(encoder, episode) -> tuple[torch.Tensor, torch.Tensor]:
    """z before and after each step of one whole stored episode, from the encoder directly."""
    with torch.no_grad():
        loc, _ = encoder(
            episode[keys.OBSERVATION][:L],
            episode[keys.ACTION][:L],
            episode[keys.NEXT, keys.REWARD][:L],
            episode[keys.NEXT, keys.OBSERVATION][:L],
        )
    T = len(episode)
    after = torch.cat([loc, loc[-1:].expand(T - L, -1)])  # held once L tuples are in
    before = torch.cat([torch.zeros_like(loc[:1]), after[:-1]])  # the prior first
    return before, after


def test_the_episode_starts_count_from_the_oldest_stored_transition(replay):
    rows, positions = replay.task_positions(0)
    starts = replay.episode_starts(rows, positions)
    kept = CAPACITY - 2 * HORIZON  # what is left of the first episode
    assert (starts[:kept] < 0).all()
    assert (starts[kept : kept + HORIZON] == kept).all()
    assert (starts[kept + HORIZON :] == kept + HORIZON).all()


def test_labels_are_the_posterior_of_the_episode_so_far(replay, encoder):
    rows, positions = replay.task_positions(1)
    kept = CAPACITY - 2 * HORIZON
    labelled = online_labelled(
        encoder, replay, rows[kept:], positions[kept:], context_steps=L, episodes_per_pass=1
    )
    stream = replay.transitions(1)[kept:]
    for first in (0, HORIZON):
        before, after = _reference(encoder, stream[first : first + HORIZON])
        episode = labelled[first : first + HORIZON]
        torch.testing.assert_close(episode[keys.LATENT_SAMPLE], before)
        torch.testing.assert_close(episode[(keys.NEXT, *keys.LATENT_SAMPLE)], after)


def test_drawn_transitions_carry_the_same_labels_in_any_order(replay, encoder):
    rows, positions = replay.task_positions(0)
    kept = CAPACITY - 2 * HORIZON
    every = online_labelled(encoder, replay, rows[kept:], positions[kept:], context_steps=L)
    order = torch.randperm(len(rows) - kept)[:40]
    drawn = online_labelled(
        encoder, replay, rows[kept:][order], positions[kept:][order], context_steps=L
    )
    torch.testing.assert_close(drawn[keys.LATENT_SAMPLE], every[keys.LATENT_SAMPLE][order])


def test_draws_skip_episodes_whose_start_is_lost_and_labelling_them_is_refused(replay, encoder):
    torch.manual_seed(1)
    rows, positions = sample_labelable(replay, 2000)
    assert (replay.episode_starts(rows, positions) >= 0).all()
    # Uniform over the labelable transitions: both tasks, every kept position reachable.
    assert set(rows.tolist()) == {0, 1}
    lost_rows, lost_positions = (t[:1] for t in replay.task_positions(0))
    with pytest.raises(ValueError, match="episode starts are no longer stored"):
        online_labelled(encoder, replay, lost_rows, lost_positions, context_steps=L)
