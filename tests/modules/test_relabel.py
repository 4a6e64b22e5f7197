"""Labels at sample time: the online z of drawn transitions, from their episodes' prefixes.

The reference labels come from the encoder called directly on each whole episode's first L
tuples of a replay that has wrapped around (its oldest episode lost its start).
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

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


# -- many short episodes: the capped draw ------------------------------------------------

SHORT_CAPACITY = 300


def _short_episodes(tasks: int = 3, seed: int = 0) -> tuple[TaskReplay, list[list[int]]]:
    """A replay of episodes 1-9 steps long, wrapped (each task wrote 400 into 300 slots).

    Also each task's stored step counts, oldest first: what the references read.
    """
    generator = torch.Generator().manual_seed(seed)
    streams = []
    for task in range(tasks):
        counts = []
        while len(counts) < 400:
            counts += list(range(int(torch.randint(1, 10, (1,), generator=generator))))
        counts = torch.tensor(counts[:400])  # the newest episode is still being collected
        streams.append(
            TensorDict(
                {
                    keys.TASK_ID: torch.full((400, 1), task),
                    keys.STEP_COUNT: counts[:, None],
                    keys.OBSERVATION: torch.randn(400, 2, generator=generator),
                },
                batch_size=[400],
            )
        )
    replay = TaskReplay(capacity_per_task=SHORT_CAPACITY, context_length=L)
    for stream in streams:
        replay.extend(stream)
    stored = [s.get(keys.STEP_COUNT).reshape(-1)[-SHORT_CAPACITY:].tolist() for s in streams]
    return replay, stored


def _reference_episodes(stored: list[int]) -> list[tuple[int, int]]:
    """(start, length) of each episode whose start is stored, by walking the step counts."""
    episodes = []
    for offset, step in enumerate(stored):
        if step == 0:
            episodes.append([offset, 0])
        if episodes and offset - episodes[-1][0] == step:
            episodes[-1][1] += 1
    return [tuple(e) for e in episodes]


def test_episode_lengths_follow_the_step_counts_to_the_newest_transition():
    replay, stored = _short_episodes()
    for row, counts in enumerate(stored):
        episodes = _reference_episodes(counts)
        starts = torch.tensor([start for start, _ in episodes])
        lengths = replay.episode_lengths(torch.full_like(starts, row), starts)
        assert lengths.tolist() == [length for _, length in episodes]
    # the newest episode is cut short by the stream's end, and counted to it
    assert sum(episodes[-1]) == SHORT_CAPACITY


def test_draws_in_episodes_stay_inside_them():
    replay, stored = _short_episodes()
    episodes = _reference_episodes(stored[1])[:5]
    starts = torch.tensor([start for start, _ in episodes])
    rows, positions = replay.sample_in_episodes(torch.ones_like(starts), starts, 500)
    assert (rows == 1).all()
    drawn_starts = replay.episode_starts(rows, positions)
    assert set(drawn_starts.tolist()) == set(starts.tolist())  # every episode, none other


def test_a_capped_draw_meets_at_most_that_many_episodes_and_keeps_transitions_equally_likely():
    replay, stored = _short_episodes()
    torch.manual_seed(0)
    counts = torch.zeros(3, SHORT_CAPACITY)
    for _ in range(2000):
        rows, positions = sample_labelable(replay, 2000, max_episodes=40)
        starts = replay.episode_starts(rows, positions)
        assert len(torch.unique(rows * SHORT_CAPACITY + starts)) <= 40
        steps = replay.gather(rows, positions, [keys.STEP_COUNT]).get(keys.STEP_COUNT)
        offsets = starts + steps.reshape(-1)  # from the task's oldest stored transition
        counts.index_put_((rows, offsets), torch.ones(len(rows)), accumulate=True)
    # Each stored transition's episode length and step, from the reference walk.
    length, step = torch.zeros(3, SHORT_CAPACITY), torch.full((3, SHORT_CAPACITY), -1.0)
    for row, steps in enumerate(stored):
        for start, n in _reference_episodes(steps):
            length[row, start : start + n] = n
            step[row, start : start + n] = torch.arange(n, dtype=torch.float)
    labelable = step >= 0
    assert (counts[~labelable] == 0).all()
    # Grouped draws vary from call to call (the 13 length-1 episodes are met by ~1,200 of
    # the 80,000 picks: 3% noise), so the check is per group: transitions of episodes of each
    # length, and at each step. Picking episodes uniformly instead of by length would draw a
    # length-1 episode's transition ~5x too often; a biased step within the episode, its
    # steps unevenly.
    expected = counts.sum() / labelable.sum()
    for groups in (length, step):
        for group in torch.unique(groups[labelable]):
            members = labelable & (groups == group)
            assert abs(counts[members].mean() / expected - 1) < 0.1, (groups is length, group)


def test_a_cap_above_the_episodes_met_leaves_the_draws_as_they_were():
    replay, _ = _short_episodes()
    torch.manual_seed(3)
    free = sample_labelable(replay, 500)
    torch.manual_seed(3)
    capped = sample_labelable(replay, 500, max_episodes=1000)
    assert all(torch.equal(a, b) for a, b in zip(free, capped, strict=True))
