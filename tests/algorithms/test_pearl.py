"""The PEARL loop: config checks, oyster's collection schedule, evaluation, exact resume."""

from __future__ import annotations

import copy
import math

import pytest
import torch

from metadreamer_rl import keys
from metadreamer_rl.algorithms import pearl
from metadreamer_rl.algorithms.pearl import PEARLConfig, PEARLTrainer
from metadreamer_rl.evaluation import evaluate_fixed_latents, meta_test
from metadreamer_rl.evaluation.latent_quality import task_identification
from metadreamer_rl.families import make_meta_env
from metadreamer_rl.families.cartpole import CARTPOLE
from metadreamer_rl.families.navigation2d import NAVIGATION2D, Navigation2DEnv
from metadreamer_rl.families.point_robot import POINT_ROBOT
from metadreamer_rl.objectives.pearl import task_posterior

TINY = {
    "iterations": 3,
    "hidden_dim": 16,
    "num_layers": 2,
    "encoder_hidden_dim": 16,
    "encoder_num_layers": 2,
    "meta_batch": 6,
    "batch_size_per_task": 4,
    "embedding_batch_size": 8,
    "initial_episodes": 1,
    "tasks_per_iteration": 2,
    "prior_episodes": 1,
    "posterior_episodes": 1,
    "extra_posterior_episodes": 1,
    "train_steps_per_iteration": 3,
}


def make_trainer(family=NAVIGATION2D, seed=0, **overrides) -> PEARLTrainer:
    return PEARLTrainer(family.grid([2, 2]), PEARLConfig(**{**TINY, **overrides}), seed=seed)


class TestConfig:
    @pytest.mark.parametrize(
        ("field", "value"),
        [
            ("latent_dim", 0),
            ("lr", -1.0),
            ("meta_batch", 0),
            ("kl_lambda", -0.1),
            ("gamma", 1.5),
            ("eval_posterior", "mode"),
            ("eval_protocol", "online"),
            ("eval_episodes", 0),
            ("iterations", 2.5),
            ("hidden_dim", True),
        ],
    )
    def test_bad_values_are_named(self, field, value):
        with pytest.raises(ValueError, match=field):
            PEARLConfig(**{field: value})

    def test_unknown_fields_are_named(self):
        with pytest.raises(ValueError, match="latent_size"):
            PEARLConfig.from_dict({"latent_size": 5})

    def test_explore_exploit_needs_an_episode_after_the_exploring_one(self):
        with pytest.raises(
            ValueError, match="eval_episodes=1 with eval_protocol='explore_exploit'"
        ):
            PEARLConfig(eval_protocol="explore_exploit", eval_episodes=1)
        PEARLConfig(eval_protocol="accumulate", eval_episodes=1)  # the prior sample alone

    def test_an_iteration_must_refill_the_encoder_replay(self):
        with pytest.raises(ValueError, match="encoder replay"):
            PEARLConfig(prior_episodes=0, posterior_episodes=0)

    def test_defaults_are_the_reference_ones(self):
        config = PEARLConfig()
        assert (config.latent_dim, config.kl_lambda, config.meta_batch) == (5, 0.1, 16)
        assert (config.embedding_batch_size, config.hidden_dim, config.num_layers) == (64, 300, 3)
        assert config.lr == 3e-4
        # oyster's meta-test: collect_paths with num_steps_per_eval / max_path_length = 3.
        assert (config.eval_protocol, config.eval_episodes, config.eval_posterior) == (
            "accumulate",
            3,
            "sample",
        )
        assert config.eval_context_steps is None


class TestCollection:
    def test_pretraining_fills_both_replays_with_every_task(self):
        trainer = make_trainer()
        trainer.pretrain()
        assert trainer.real_frames == 4 * 100
        for task_id in range(4):
            assert trainer.rl_replay.num_transitions(task_id) == 100
            assert trainer.encoder_replay.num_transitions(task_id) == 100

    def test_iteration_refreshes_the_encoder_replay_of_the_collected_tasks(self):
        trainer = make_trainer()
        trainer.pretrain()
        trainer.train_iteration()
        # Two tasks collected: 3 episodes each into the RL replay, and their encoder replay
        # emptied and refilled with the prior and posterior episodes only (not the extra ones).
        assert trainer.real_frames == 4 * 100 + 2 * 3 * 100
        rl = sorted(trainer.rl_replay.num_transitions(t) for t in range(4))
        encoder = sorted(trainer.encoder_replay.num_transitions(t) for t in range(4))
        assert rl == [100, 100, 400, 400]
        assert encoder == [100, 100, 200, 200]
        assert trainer.updates == TINY["train_steps_per_iteration"]
        assert trainer.iteration == 1

    def test_meta_batch_larger_than_the_task_set_draws_with_replacement(self):
        trainer = make_trainer(meta_batch=6)
        ids = trainer._meta_batch()
        assert len(ids) == 6
        assert set(ids) <= set(range(4))
        assert len(set(make_trainer(meta_batch=3)._meta_batch())) == 3

    def test_replays_keep_only_what_the_losses_read(self):
        trainer = make_trainer()
        trainer.pretrain()
        stored = trainer.rl_replay.transitions(0)
        assert ("latent", "sample") not in stored.keys(True)
        assert ("next", "reward") in stored.keys(True)


class TestTraining:
    def test_an_update_changes_the_encoder_actor_and_critic(self):
        trainer = make_trainer()
        trainer.pretrain()
        before = copy.deepcopy(trainer.loss.state_dict())
        terms = trainer.update()
        after = trainer.loss.state_dict()
        assert {"loss_kl", "loss_qvalue", "loss_value", "loss_actor"} <= set(terms.keys())
        for prefix in ("encoder.", "sac_loss.actor_network_params", "sac_loss.qvalue_network"):
            names = [k for k in before if k.startswith(prefix)]
            assert names, prefix
            assert any(not torch.equal(before[k], after[k]) for k in names), prefix

    def test_discrete_actions_run_with_discrete_sac(self):
        trainer = make_trainer(family=CARTPOLE)
        metrics = trainer.train_iteration()
        assert "loss_value" not in metrics
        result = trainer.evaluate(CARTPOLE.grid([2, 1]))
        assert result.returns.shape == (2, 3)
        assert torch.isfinite(result.returns).all()

    def test_evaluation_adapts_from_the_prior_and_is_seeded(self):
        trainer = make_trainer()
        trainer.train_iteration()
        tasks = NAVIGATION2D.grid([3, 1])
        first = trainer.evaluate(tasks, seed=3)
        again = trainer.evaluate(tasks, seed=3)
        assert first.returns.shape == (3, 3)
        assert torch.equal(first.returns, again.returns)
        assert trainer.evaluate_prior(tasks).returns.shape == (3, 1)
        # The first episode acts on a prior sample: another seed, another draw.
        assert not torch.equal(trainer.evaluate(tasks, seed=4).returns[:, 0], first.returns[:, 0])

    def test_the_last_episode_starts_from_the_envs_third_draw(self):
        """As a 3-episode MetaDreamer meta-test's does: both compare on the same starts."""
        trainer = make_trainer(family=POINT_ROBOT)
        tasks = POINT_ROBOT.grid([3, 1])
        result = trainer.evaluate(tasks, seed=2)
        env = make_meta_env(tasks, seed=2)
        starts = [env.reset()[keys.OBSERVATION] for _ in range(3)]
        torch.testing.assert_close(result.last_episode[:, 0][keys.OBSERVATION], starts[2])

    @pytest.mark.parametrize(
        ("protocol", "episodes", "context"), [("accumulate", 3, None), ("explore_exploit", 2, 10)]
    )
    def test_evaluation_is_meta_test_under_the_configured_protocol(
        self, protocol, episodes, context
    ):
        trainer = make_trainer(
            eval_protocol=protocol, eval_episodes=episodes, eval_context_steps=context
        )
        tasks = NAVIGATION2D.grid([3, 1])
        result = trainer.evaluate(tasks, seed=1)
        expected = meta_test(
            make_meta_env(tasks, seed=1),
            trainer.encoder,
            trainer.actor,
            num_episodes=episodes,
            # None: every transition of the meta-test episodes enters the context.
            context_steps=context or episodes * Navigation2DEnv.horizon,
            protocol=protocol,
            posterior="sample",
            generator=torch.Generator().manual_seed(1),
        )
        assert torch.equal(result.returns, expected.returns)
        assert torch.equal(result.latents, expected.latents)


class TestResume:
    def test_resumed_iteration_is_bit_identical(self):
        trainer = make_trainer()
        trainer.train_iteration()
        state = copy.deepcopy(trainer.state_dict())
        rng = torch.get_rng_state()
        trainer.train_iteration()
        expected = trainer.loss.state_dict()

        resumed = make_trainer(seed=1)  # other initial weights: all must come from the state
        resumed.load_state_dict(state)
        torch.set_rng_state(rng)
        resumed.train_iteration()
        for name, value in expected.items():
            assert torch.equal(resumed.loss.state_dict()[name], value), name
        assert resumed.real_frames == trainer.real_frames

    def test_state_of_another_config_or_family_is_refused(self):
        state = make_trainer().state_dict()
        with pytest.raises(ValueError, match="kl_lambda"):
            make_trainer(kl_lambda=0.5).load_state_dict(state)
        with pytest.raises(ValueError, match="family"):
            make_trainer(family=CARTPOLE).load_state_dict(state)
        with pytest.raises(ValueError, match="lacks"):
            make_trainer().load_state_dict({"config": state["config"]})


@pytest.mark.parametrize("family", [NAVIGATION2D, CARTPOLE], ids=["navigation2d", "cartpole"])
def test_latent_quality_is_logged_and_leaves_training_streams_alone(family):
    trainer = make_trainer(family)
    trainer.pretrain()
    tasks = family.grid([2, 1])
    adapted = trainer.evaluate(tasks)
    state = trainer.generator.get_state()
    quality = trainer.latent_quality(tasks, adapted)
    assert set(quality) == {"readout_error", "readout_error_mean", "latent_gap"}
    assert all(math.isfinite(v) for v in quality.values())
    assert torch.equal(trainer.generator.get_state(), state)


@pytest.mark.parametrize("family", [NAVIGATION2D, CARTPOLE], ids=["navigation2d", "cartpole"])
def test_training_task_metrics_set_stored_context_beside_meta_test(family):
    trainer = make_trainer(family, eval_posterior="mean")
    trainer.pretrain()
    state = trainer.generator.get_state()
    metrics = trainer.training_task_metrics(seed=2)
    assert torch.equal(trainer.generator.get_state(), state)  # training streams untouched
    assert set(metrics) == {
        "train_stored_return",
        "train_adapted_return",
        "train_task_identification",
    }
    # Stored context: z from a context of each task's encoder replay, held for as many
    # episodes as meta-test runs (the last ones start alike).
    context = trainer.encoder_replay.sample_per_task(
        TINY["embedding_batch_size"],
        trainer.tasks.task_ids.tolist(),
        generator=torch.Generator().manual_seed(2),
    )
    loc, _ = task_posterior(trainer.encoder, context)
    stored = evaluate_fixed_latents(
        make_meta_env(trainer.tasks, seed=2),
        trainer.actor,
        loc,
        num_episodes=trainer.config.eval_episodes,
    )
    assert metrics["train_stored_return"] == pytest.approx(stored.post_adaptation_return)
    adapted = trainer.evaluate(trainer.tasks, seed=2)
    assert metrics["train_adapted_return"] == pytest.approx(adapted.post_adaptation_return)
    assert metrics["train_task_identification"] == task_identification(loc, adapted.latents)


def test_prior_context_return_reads_z_from_prior_z_episodes_of_the_tasks(monkeypatch):
    """A reference built by hand: prior-z episodes, a context of them, z held for meta-test."""
    trainer = make_trainer(eval_posterior="mean", prior_episodes=2)
    trainer.pretrain()
    tasks = NAVIGATION2D.grid([3, 1])
    state, global_state = trainer.generator.get_state(), torch.get_rng_state()
    value = trainer.prior_context_return(tasks, seed=4)
    assert torch.equal(trainer.generator.get_state(), state)  # training streams untouched
    assert torch.equal(torch.get_rng_state(), global_state)
    assert value == trainer.prior_context_return(tasks, seed=4)  # seeded
    seen = []
    original = pearl.task_posterior

    def recorded(encoder, context, **kwargs):
        seen.append(context)
        return original(encoder, context, **kwargs)

    monkeypatch.setattr(pearl, "task_posterior", recorded)
    trainer.prior_context_return(tasks, seed=4)
    (context,) = seen
    assert context.shape == (3, TINY["embedding_batch_size"])
    # Every context transition is one of the task's own: its reward is -||s' - goal||.
    goals = tasks.factors[:, None]
    expected = -(context[keys.NEXT, keys.OBSERVATION] - goals).norm(dim=-1, keepdim=True)
    torch.testing.assert_close(context[keys.NEXT, keys.REWARD], expected)
    loc, _ = original(trainer.encoder, context)
    held = evaluate_fixed_latents(
        make_meta_env(tasks, seed=4), trainer.actor, loc, num_episodes=trainer.config.eval_episodes
    )
    assert value == pytest.approx(held.post_adaptation_return)
