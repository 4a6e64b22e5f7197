"""A family defined outside the package: its env class and one `register_family` call are all
the library needs. The env contract, name lookups, an encoder-decoder run with its five metrics
then work on it as on the built-in families, with its own run defaults and figure hook."""

from __future__ import annotations

import json
import math

import pytest
import test_registry_contract as contract
import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, TensorSpec
from torchrl.envs.utils import check_env_specs

from metadreamer_rl import keys, registry
from metadreamer_rl.algorithms import EncoderDecoderConfig, MetaDreamerConfig, PEARLConfig
from metadreamer_rl.experiments import (
    EncoderDecoderRunConfig,
    MetaDreamerRunConfig,
    run_encoder_decoder,
)
from metadreamer_rl.experiments.baselines import BaselineRunConfig
from metadreamer_rl.experiments.encoder_decoder import load_encoder_decoder
from metadreamer_rl.experiments.metadreamer import POLICY_MODEL_DEFAULTS
from metadreamer_rl.families import MetaEnv, get_env_class, make_meta_env, register_family
from metadreamer_rl.reports import METRICS
from metadreamer_rl.tasks import GenerativeFactor, TaskFamily, TaskSet, make_splits

DRIFT1D = TaskFamily(
    name="test_drift1d",
    factors=(GenerativeFactor("goal", -1.0, 1.0, "m", "where the reward peaks"),),
    constants={"horizon": 20},
)
STEP = 0.2
DRIFT1D_RUN_DEFAULTS = {"encoder_decoder": {"model": {"physics": False}}}  # no physics prior


class Drift1DEnv(MetaEnv):
    """A point on a line moving towards a task's goal: reward ``-|x' - goal|``."""

    family = DRIFT1D
    state_dim = 1
    action_dim = 1
    horizon = 20
    # Its tuned defaults and its own figures, declared beside it (here: in this test module).
    run_defaults = DRIFT1D_RUN_DEFAULTS
    analysis = __name__

    def _make_observation_spec(self) -> TensorSpec:
        return Bounded(-3.0, 3.0, shape=(*self.batch_size, 1), device=self.device)

    def _make_action_spec(self) -> TensorSpec:
        return Bounded(-1.0, 1.0, shape=(*self.batch_size, 1), device=self.device)

    def _initial_state(self, num: int) -> torch.Tensor:
        return torch.rand(num, 1, generator=self._generator, device=self.device) - 0.5

    def _transition(self, state, action, factors) -> torch.Tensor:
        return (state + STEP * action).clamp(-3.0, 3.0)

    def _reward(self, state, action, next_state, factors) -> torch.Tensor:
        return -(next_state - factors).abs()

    @classmethod
    def is_terminal(cls, observation: torch.Tensor) -> torch.Tensor:
        """Episodes end at the horizon only."""
        return torch.zeros(*observation.shape[:-1], 1, dtype=torch.bool, device=observation.device)

    @classmethod
    def speculate_factors(cls, transitions: TensorDictBase) -> torch.Tensor:
        """The goal by least squares: r^2 - x'^2 = -2 x' g + g^2 is linear in (g, g^2)."""
        x = transitions.get((keys.NEXT, keys.OBSERVATION)).double()
        r = transitions.get((keys.NEXT, keys.REWARD)).double()
        design = torch.cat([-2 * x, torch.ones_like(r)], dim=-1)
        solution = torch.linalg.lstsq(design, r.square() - x.square()).solution
        return solution[..., :1, 0].float()


def encoder_decoder_figures(trainer, context, run_dir, seed) -> None:
    """The family's figure hook: here, the posterior means of its context windows as JSON."""
    z = trainer.infer(context)[0]
    (run_dir / "drift_latents.json").write_text(json.dumps({"seed": seed, "z": z.tolist()}))


def encoder_decoder_metrics(trainer, seed) -> dict[str, float]:
    """The family's metrics hook: here, the decoder's weight count."""
    return {"decoder_parameters": float(sum(p.numel() for p in trainer.decoder.parameters()))}


@pytest.fixture(scope="module", autouse=True)
def registered():
    assert register_family(Drift1DEnv) is Drift1DEnv  # the one call
    yield
    registry._ENV_CLASSES.pop(DRIFT1D.name)


def test_the_env_meets_torchrl_s_contract():
    env = make_meta_env(DRIFT1D.grid([3]), seed=0)
    check_env_specs(env)
    rollout = env.rollout(Drift1DEnv.horizon, break_when_any_done=False)
    assert rollout.shape == (3, Drift1DEnv.horizon)
    assert rollout[keys.NEXT, keys.DONE][:, -1].all()
    goals = rollout[keys.FACTORS][:, 0]
    reward = rollout[keys.NEXT, keys.REWARD][:, 0]
    assert torch.allclose(reward, -(rollout[keys.NEXT, keys.OBSERVATION][:, 0] - goals).abs())
    with pytest.raises(ValueError, match="goal"):
        make_meta_env(TaskSet(DRIFT1D, torch.tensor([[1.5]])))


@pytest.mark.parametrize(
    "check",
    [
        contract.test_torchrl_s_checks_pass,
        contract.test_random_steps_stay_inside_the_specs_and_count,
        contract.test_the_same_seed_gives_the_same_rollout,
        contract.test_set_tasks_and_its_refusals,
        contract.test_a_factor_past_its_physical_range_is_named,
    ],
    ids=lambda check: check.__name__.removeprefix("test_"),
)
def test_the_registry_contract_holds(check):
    check(Drift1DEnv)


def test_the_family_is_found_by_name_everywhere():
    assert get_env_class("test_drift1d") is Drift1DEnv
    splits = make_splits(DRIFT1D, train_grid=[4], num_interpolation=4, seed=0)
    assert TaskSet.from_dict(splits.train.to_dict()).family is DRIFT1D
    assert type(make_meta_env(splits.interpolation)) is Drift1DEnv


def test_speculation_recovers_the_goal():
    tasks = DRIFT1D.grid([5])
    rollout = make_meta_env(tasks, seed=1).rollout(Drift1DEnv.horizon)
    assert torch.allclose(Drift1DEnv.speculate_factors(rollout), tasks.factors, atol=1e-4)


def test_its_run_configs_take_the_library_defaults_and_its_own_only():
    # Fields the family leaves out keep the config dataclasses' defaults, never another
    # family's tuning.
    model = EncoderDecoderRunConfig.for_family("test_drift1d").model_config()
    assert model == EncoderDecoderConfig(physics=False)
    policy = MetaDreamerRunConfig.for_family("test_drift1d")
    assert policy.model_config() == EncoderDecoderConfig(physics=False, **POLICY_MODEL_DEFAULTS)
    assert policy.loop_config() == MetaDreamerConfig(sources=("R",))
    pearl = BaselineRunConfig.for_family("pearl", "test_drift1d").algo_config()
    assert pearl == PEARLConfig()


def test_an_encoder_decoder_run_and_its_metrics(tmp_path):
    config = EncoderDecoderRunConfig.for_family(
        "test_drift1d",
        num_train_tasks=6,
        rollouts_per_task=2,
        num_steps=30,
        logger="none",
        model={
            "latent_dim": 2,
            "context_length": 8,
            "encoder_hidden_dim": 16,
            "decoder_hidden_dim": 16,
        },
        evaluation={"num_train_batches": 10, "num_test_batches": 5, "max_imagined_latents": 8},
    )
    metrics = run_encoder_decoder(config, tmp_path, progress=False)
    assert json.loads((tmp_path / "metrics.json").read_text()) == metrics
    for name in METRICS:
        assert metrics[name] is None or math.isfinite(metrics[name]), name
    assert 0.0 <= metrics["disentanglement_score"] <= 1.0
    assert metrics["sfi_error/goal"] >= 0.0
    assert config.model_config().physics is False  # from the family's run_defaults
    figure = json.loads((tmp_path / "drift_latents.json").read_text())  # from its hook
    assert figure["seed"] == 0
    assert torch.tensor(figure["z"]).shape[-1] == 2
    parameters = sum(p.numel() for p in load_encoder_decoder(tmp_path).decoder.parameters())
    assert metrics["family/decoder_parameters"] == parameters  # from its metrics hook
