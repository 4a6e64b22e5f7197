"""Walker-2D's velocity tracking of meta-test episodes, against numbers worked out by hand."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from metadreamer_rl import keys
from metadreamer_rl.evaluation.adaptation import evaluate_fixed_latents
from metadreamer_rl.experiments.family_hooks import family_episode_metrics
from metadreamer_rl.families.walker2d import WALKER2D, Walker2DEnv
from metadreamer_rl.families.walker2d.tracking import velocity_tracking
from metadreamer_rl.tasks import TaskSet

T = 1000


def _episode(velocities: list[float], ends: list[int | None]) -> TensorDict:
    """Rows at a constant forward velocity, each done at step ``end`` (1-based; None: never)."""
    N = len(velocities)
    observation = torch.zeros(N, T, 17)
    observation[..., 8] = torch.tensor(velocities)[:, None]
    done = torch.zeros(N, T, 1, dtype=torch.bool)
    for row, end in enumerate(ends):
        if end is not None:
            done[row, end - 1 :] = True  # done stays set after the end, as a stopped rollout's
    # The steps after a row's end hold junk a real rollout would: they must not count.
    for row, end in enumerate(ends):
        if end is not None:
            observation[row, end:, 8] = 100.0
    return TensorDict(
        {keys.NEXT: {keys.OBSERVATION: observation, keys.DONE: done}}, batch_size=[N, T]
    )


def test_error_after_the_first_100_steps_and_the_survival_shares():
    # Row 0: 1.0 m/s against a goal of 1.5, the whole horizon. Row 1: 0.0 against -1.0 until
    # step 900 (long). Row 2: ends at 899 (not long). Row 3: falls at step 50 (never settles).
    episode = _episode([1.0, 0.0, 2.0, 3.0], [None, 900, 899, 50])
    result = velocity_tracking(episode, torch.tensor([1.5, -1.0, 2.0, 0.0]))
    assert result["velocity_error"] == pytest.approx((0.5 + 1.0 + 0.0) / 3)
    assert result["settled_share"] == 0.75
    assert result["long_episode_share"] == 0.5


def test_the_start_up_steps_do_not_count():
    episode = _episode([0.0], [None])
    episode[keys.NEXT, keys.OBSERVATION][0, :100, 8] = 50.0  # getting up to speed
    assert velocity_tracking(episode, torch.tensor([0.0]))["velocity_error"] == 0.0
    episode[keys.NEXT, keys.OBSERVATION][0, 100, 8] = float(T - 100)  # the first counted step
    assert velocity_tracking(episode, torch.tensor([0.0]))["velocity_error"] == 1.0


def test_no_task_past_the_start_up_has_no_error():
    result = velocity_tracking(_episode([1.0, 1.0], [6, 100]), torch.tensor([0.0, 0.0]))
    assert result == {"velocity_error": None, "settled_share": 0.0, "long_episode_share": 0.0}


def test_disagreeing_shapes_are_named():
    with pytest.raises(ValueError, match=r"episode \[N, T\] and v_goal \[N\] disagree"):
        velocity_tracking(_episode([1.0, 1.0], [None, None]), torch.zeros(3))


class _Stand(torch.nn.Module):
    """Holds every joint near zero (a PD law): stands, mostly, at about 0 m/s."""

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return (-observation[..., 2:8] - 0.1 * observation[..., 11:17]).clamp(-1, 1)


def test_the_hook_reads_a_meta_test_episode_of_the_real_walker():
    factors = torch.tensor([[9.81, 1.0], [4.9, -2.0], [0.98, 3.0], [19.6, -3.0]])
    tasks = TaskSet(WALKER2D, factors, split="test")
    stand = TensorDictModule(_Stand(), [keys.OBSERVATION], [keys.ACTION])
    result = evaluate_fixed_latents(Walker2DEnv(tasks, seed=0), stand, torch.zeros(4, 1))
    metrics = family_episode_metrics(tasks, result)
    lengths = result.lengths[:, 0].tolist()
    assert min(lengths) > 100  # every row settles; the heaviest one falls later
    assert metrics["episode/settled_share"] == 1.0
    assert metrics["episode/long_episode_share"] == sum(n >= 900 for n in lengths) / 4
    assert sum(n == 1000 for n in lengths) >= 2  # both outcomes occur among the rows
    velocity = result.last_episode[keys.NEXT, keys.OBSERVATION][..., 8]
    errors = [
        sum(abs(float(velocity[row, t]) - float(factors[row, 1])) for t in range(100, n))
        / (n - 100)
        for row, n in enumerate(lengths)
    ]
    assert metrics["episode/velocity_error"] == pytest.approx(sum(errors) / 4)
