"""`between_task_error`: the decoder's rewards and next states between the real tasks."""

from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn

from metadreamer_rl import keys
from metadreamer_rl.data import collect_transitions
from metadreamer_rl.evaluation.between_tasks import (
    between_task_error,
    decoder_errors,
    tasks_between,
)
from metadreamer_rl.families.navigation2d import NAVIGATION2D

TASKS = NAVIGATION2D.grid([3, 2])  # the latent of the exact model below is the goal itself


class ExactNavigationDecoder(nn.Module):
    """Navigation-2D's true model with the goal read straight from z (written out here)."""

    def forward(self, observation, action, latent):
        next_observation = (observation + 0.1 * action).clamp(-4.0, 4.0)
        return next_observation, self.reward(observation, action, next_observation, latent)

    def reward(self, observation, action, next_observation, latent):
        return -((next_observation - latent) ** 2).sum(-1, keepdim=True).sqrt()


class ConstantEncoder(nn.Module):
    """Posterior N(value, 1) whatever the context."""

    def __init__(self, value):
        super().__init__()
        self.value = torch.tensor(value)

    def forward(self, observation, action, reward, next_observation):
        loc = self.value.expand(*observation.shape[:-1], 2)
        return loc, torch.ones_like(loc)


class NearStartDecoder(ExactNavigationDecoder):
    """The true reward within 1 m of the start; beyond, that of the nearest point 1 m out."""

    def reward(self, observation, action, next_observation, latent):
        reach = next_observation.norm(dim=-1, keepdim=True).clamp_min(1.0)
        return super().reward(observation, action, next_observation / reach, latent)


def _goal_seeker() -> TensorDictModule:
    """Heads for the goal its z names at full speed (Navigation-2D moves 0.1 * action)."""
    return TensorDictModule(
        lambda observation, z: ((z - observation) / 0.1).clamp(-1.0, 1.0),
        in_keys=[keys.OBSERVATION, keys.LATENT_SAMPLE],
        out_keys=[keys.ACTION],
    )


def _errors(decoder=None, latents=TASKS.factors, **options) -> dict[str, float]:
    """`between_task_error` on TASKS with a constant encoder (z at the origin)."""
    decoder = ExactNavigationDecoder() if decoder is None else decoder
    return between_task_error(
        ConstantEncoder([0.0, 0.0]), decoder, TASKS, latents, context_length=10, **options
    )


def test_tasks_between_mix_every_pair():
    between, pairs, lam = tasks_between(TASKS, fractions=(0.25, 0.5))
    assert len(between) == 15 * 2
    assert pairs.shape == (30, 2)
    assert lam.tolist()[:2] == [0.25, 0.5]
    i, j = pairs[3].tolist()  # the second pair, mixed at 0.5
    expected = 0.5 * TASKS.factors[i] + 0.5 * TASKS.factors[j]
    assert torch.allclose(between.factors[3], expected)
    assert between.family is NAVIGATION2D


@pytest.mark.parametrize("fractions", [(), (0.0,), (0.5, 1.0)])
def test_tasks_between_refuse_mixes_outside_the_open_interval(fractions):
    with pytest.raises(ValueError, match="fractions"):
        tasks_between(TASKS, fractions)


def test_tasks_between_need_two_tasks():
    with pytest.raises(ValueError, match="two tasks"):
        tasks_between(TASKS[:1])


def test_an_exact_decoder_is_exact_between_tasks_but_not_at_the_nearer_one():
    errors = between_task_error(
        ConstantEncoder([0.0, 0.0]),
        ExactNavigationDecoder(),
        TASKS,
        TASKS.factors,  # z = goal: a mix of z is the goal between
        context_length=10,
    )
    for kind in ("reward", "transition"):
        assert errors[f"between_{kind}_error_interpolated"] < 1e-5
        assert errors[f"between_{kind}_error_real"] < 1e-5
    assert errors["between_transition_error_nearest"] < 1e-5  # the dynamics are task-free
    assert errors["between_reward_error_nearest"] > 0.1
    # The constant encoder's z is the origin: the error of predicting -||s'|| for every task.
    between = tasks_between(TASKS)[0]
    data = collect_transitions(between, rollouts_per_task=2, seed=0)
    wrong = -data[keys.NEXT, keys.OBSERVATION].norm(dim=-1, keepdim=True)
    expected = (wrong - data[keys.NEXT, keys.REWARD]).square().mean().sqrt()
    assert errors["between_reward_error_own"] == pytest.approx(float(expected), rel=1e-5)


def test_the_measurement_leaves_the_global_rng_alone():
    torch.manual_seed(3)
    expected = torch.rand(3)
    torch.manual_seed(3)
    _errors(actor=_goal_seeker())
    assert torch.equal(torch.rand(3), expected)


def test_bad_latents_are_named():
    with pytest.raises(ValueError, match="task_latents"):
        _errors(latents=TASKS.factors[:2])
    data = collect_transitions(TASKS, steps=5)
    with pytest.raises(ValueError, match="latents"):
        decoder_errors(ExactNavigationDecoder(), torch.zeros(2, 2), data)


def test_the_policys_states_are_scored_at_the_mixed_latent():
    exact = _errors(actor=_goal_seeker())
    assert exact["between_reward_error_policy"] < 1e-5
    assert exact["between_transition_error_policy"] < 1e-5
    # A reward right near the start only: random actions barely leave it, the policy's
    # episodes reach the goals, where the error shows.
    near_start = _errors(NearStartDecoder(), actor=_goal_seeker())
    random_states = near_start["between_reward_error_interpolated"]
    assert near_start["between_reward_error_policy"] > 3 * random_states
    assert "between_reward_error_policy" not in _errors(NearStartDecoder())


def test_decoder_errors_score_only_the_valid_steps():
    data = collect_transitions(TASKS, steps=6, seed=0)
    valid = torch.ones(data.shape, dtype=torch.bool)
    valid[:, 4:] = False
    spoiled = data.clone()
    spoiled[keys.NEXT, keys.REWARD][:, 4:] = 100.0
    spoiled[keys.NEXT, keys.OBSERVATION][:, 4:] = 100.0
    decoder, latents = ExactNavigationDecoder(), TASKS.factors
    errors = decoder_errors(decoder, latents, spoiled, valid=valid)
    assert errors == decoder_errors(decoder, latents, data[:, :4])
    assert decoder_errors(decoder, latents, spoiled)["reward"] > 10
