"""The two test families of `own_families`: their physics at the range ends, their factor
speculation, and that a run on them gets the library's defaults only (the env contract they
meet is checked with every registered family's, in test_registry_contract.py)."""

from __future__ import annotations

import own_families as own
import pytest
import torch

from metadreamer_rl import keys
from metadreamer_rl.algorithms import EncoderDecoderConfig, MetaDreamerConfig
from metadreamer_rl.experiments import MetaDreamerRunConfig
from metadreamer_rl.experiments.metadreamer import POLICY_MODEL_DEFAULTS
from metadreamer_rl.experiments.variants import VARIANTS
from metadreamer_rl.families import get_env_class, make_meta_env
from metadreamer_rl.modules.decoders import MLPTransition, make_decoder

ENVS = [own.PolarGoalEnv, own.SteerGainEnv]
NAMES = [env.family.name for env in ENVS]


def _step(tasks, action):
    env = make_meta_env(tasks, seed=0)
    td = env.reset()
    td[keys.ACTION] = action.expand(len(tasks), 2)
    return env.step(td)[keys.NEXT]


def test_polar_goals_at_both_ends_of_both_ranges():
    # bearing 0 / pi and distance 1 / 2.5: goals on the x axis, on either side.
    tasks = own.POLAR_GOAL.grid([2, 2])
    goals = own.PolarGoalEnv.goal(tasks.factors)
    expected = torch.tensor([[1.0, 0.0], [2.5, 0.0], [-1.0, 0.0], [-2.5, 0.0]])
    torch.testing.assert_close(goals, expected, atol=1e-6, rtol=0)
    out = _step(tasks, torch.tensor([1.0, 0.0]))  # one step of 0.1 m along +x
    torch.testing.assert_close(out[keys.OBSERVATION], torch.tensor([[0.1, 0.0]]).expand(4, 2))
    torch.testing.assert_close(
        out[keys.REWARD].squeeze(-1), torch.tensor([-0.9, -2.4, -1.1, -2.6]), atol=1e-6, rtol=0
    )


def test_steering_turns_and_scales_the_command_at_the_range_ends():
    tasks = own.STEER_GAIN.grid([2, 2])  # steer -2.4 / 2.4, gain 0.5 / 1.5
    out = _step(tasks, torch.tensor([1.0, 0.0]))
    steer, gain = tasks.factors.unbind(-1)
    expected = 0.1 * gain[:, None] * torch.stack([steer.cos(), steer.sin()], dim=-1)
    torch.testing.assert_close(out[keys.OBSERVATION], expected)
    goal = torch.tensor(own.STEER_GOAL)
    torch.testing.assert_close(out[keys.REWARD], -(expected - goal).norm(dim=-1, keepdim=True))
    assert sorted(set(steer.tolist())) == pytest.approx([-2.4, 2.4])
    assert sorted(set(gain.tolist())) == pytest.approx([0.5, 1.5])


def test_the_walls_hold_a_fast_point():
    tasks = own.STEER_GAIN.grid([2, 2])
    env = make_meta_env(tasks, seed=0)
    td = env.reset()
    for _ in range(40):  # at gain 1.5 that is 6 m of commands towards a wall 4 m away
        td[keys.ACTION] = torch.tensor([[1.0, 1.0]]).expand(4, 2)
        td = env.step(td)[keys.NEXT].exclude(keys.REWARD, keys.DONE, "terminated", "truncated")
        td = td.set(keys.FACTORS, tasks.factors).set(keys.TASK_ID, tasks.task_ids)
    assert bool((td[keys.OBSERVATION].abs() <= 4.0).all())


@pytest.mark.parametrize("env_class", ENVS, ids=NAMES)
def test_speculation_recovers_the_factors(env_class):
    tasks = env_class.family.grid([3, 2])
    rollout = make_meta_env(tasks, seed=2).rollout(env_class.horizon)
    speculated = env_class.speculate_factors(rollout)
    torch.testing.assert_close(speculated, tasks.factors, atol=1e-3, rtol=0)


@pytest.mark.parametrize("name", NAMES)
def test_a_run_on_them_gets_the_library_defaults_only(name):
    config = MetaDreamerRunConfig.for_family(name, variant="R8I8x")
    assert config.loop_config() == MetaDreamerConfig(**VARIANTS["R8I8x"].loop_overrides())
    assert config.model_config() == EncoderDecoderConfig(**POLICY_MODEL_DEFAULTS)
    assert get_env_class(name).reward_model(latent_dim=4, hidden_dim=8) is None


def test_the_library_default_decoder_is_informed_where_a_prior_is_given():
    polar = make_decoder(own.PolarGoalEnv, latent_dim=4)
    steer = make_decoder(own.SteerGainEnv, latent_dim=4)
    assert not isinstance(polar.transition, MLPTransition)
    assert isinstance(steer.transition, MLPTransition)
