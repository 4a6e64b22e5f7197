"""The env contract every registered family meets, parametrised over the registry itself.

Only what holds for any family: specs, outputs inside them, step counts, seeding, task changes
and refused tasks. The behaviour-specific checks of the families with a 100-step horizon are
in test_meta_env.py; a family registered from outside runs these too (test_own_family.py),
and the registry here holds the two test families of own_families.py beside the built-in ones.
"""

from __future__ import annotations

import own_families  # noqa: F401 - registers the test families, so that they are checked too
import pytest
import torch
from torchrl.envs.utils import check_env_specs, step_mdp

from metadreamer_rl import keys
from metadreamer_rl.families import ENV_CLASSES, MetaEnv
from metadreamer_rl.tasks import TaskSet

FAMILIES = [pytest.param(cls, id=name) for name, cls in ENV_CLASSES.items()]
STEPS = 4


def _env(env_class: type[MetaEnv], batch: int = 2, seed: int = 0) -> MetaEnv:
    return env_class(env_class.family.sample_uniform(batch, seed=seed), seed=seed)


@pytest.mark.parametrize("env_class", FAMILIES)
def test_torchrl_s_checks_pass(env_class):
    check_env_specs(_env(env_class))


@pytest.mark.parametrize("env_class", FAMILIES)
def test_random_steps_stay_inside_the_specs_and_count(env_class):
    env = _env(env_class, batch=3)
    td = env.reset()
    assert torch.equal(td[keys.STEP_COUNT], torch.zeros(3, 1, dtype=torch.int64))
    assert torch.equal(td[keys.FACTORS], env.factors)
    for t in range(1, STEPS + 1):
        td = env.rand_step(td)
        nxt = td[keys.NEXT]
        for key in env.observation_spec.keys(True, True):
            assert env.observation_spec[key].is_in(nxt[key]), key
        assert env.reward_spec.is_in(nxt[keys.REWARD])
        assert torch.isfinite(nxt[keys.REWARD]).all()
        running = ~nxt[keys.DONE][:, 0]
        assert (nxt[keys.STEP_COUNT][running, 0] == t).all()
        td = step_mdp(td)
        if nxt[keys.DONE].any():
            break


@pytest.mark.parametrize("env_class", FAMILIES)
def test_the_same_seed_gives_the_same_rollout(env_class):
    rollouts = []
    for _ in range(2):
        env = _env(env_class, seed=3)
        torch.manual_seed(0)  # the random actions
        rollouts.append(env.rollout(STEPS, break_when_any_done=False))
    for key in (keys.OBSERVATION, (keys.NEXT, keys.OBSERVATION), (keys.NEXT, keys.REWARD)):
        assert torch.equal(rollouts[0][key], rollouts[1][key]), key


@pytest.mark.parametrize("env_class", FAMILIES)
def test_set_tasks_and_its_refusals(env_class):
    family = env_class.family
    env = _env(env_class, batch=2)
    env.reset()
    other = family.sample_uniform(2, seed=9)
    env.set_tasks(other)
    assert torch.equal(env.reset()[keys.FACTORS], other.factors)
    with pytest.raises(ValueError, match="got 3 tasks for an env of batch size 2"):
        env.set_tasks(family.sample_uniform(3, seed=0))
    with pytest.raises(ValueError, match="needs at least one task, got none"):
        env_class(family.sample_uniform(2, seed=0)[:0])


@pytest.mark.parametrize("env_class", FAMILIES)
def test_a_factor_past_its_physical_range_is_named(env_class):
    family = env_class.family
    factor = family.factors[0]
    beyond = factor.physical_high if factor.physical_high is not None else factor.high
    factors = family.sample_uniform(1, seed=0).factors.clone()
    factors[0, 0] = beyond + max(1.0, abs(beyond))
    with pytest.raises(ValueError, match=factor.name):
        env_class(TaskSet(family, factors, allow_extrapolation=True))
    with pytest.raises(ValueError, match=factor.name):
        env_class(factors)
