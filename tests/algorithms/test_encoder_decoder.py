"""The encoder-decoder trainer: updates, beta warm-up, exact resumption, config validation."""

from __future__ import annotations

import copy
import math
from dataclasses import asdict

import pytest
import torch

from metadreamer_rl import keys
from metadreamer_rl.algorithms import EncoderDecoderConfig, EncoderDecoderTrainer
from metadreamer_rl.algorithms.loop import Every
from metadreamer_rl.data import TaskReplay, collect_transitions
from metadreamer_rl.families import CartPoleEnv, MetaEnv, Navigation2DEnv

ENV_CLASSES = [
    pytest.param(Navigation2DEnv, id="navigation2d"),
    pytest.param(CartPoleEnv, id="cartpole"),
]
CHECKPOINT_KEYS = ("config", "family", "networks", "optimizer", "iteration", "generator")


def _small_config(**overrides) -> EncoderDecoderConfig:
    base = {
        "latent_dim": 3,
        "encoder_hidden_dim": 16,
        "decoder_hidden_dim": 16,
        "context_length": 6,
        "windows_per_task": 2,
        "tasks_per_batch": 3,
        "beta_warmup_steps": 4,
        "beta": 2.0,
    }
    return EncoderDecoderConfig(**{**base, **overrides})


def _replay(env_class: type[MetaEnv], L: int = 6, num_tasks: int = 4) -> TaskReplay:
    tasks = env_class.family.sample_uniform(num_tasks, seed=0)
    replay = TaskReplay(capacity_per_task=100, context_length=L)
    replay.extend(collect_transitions(tasks, rollouts_per_task=1, steps=30, seed=0))
    return replay


def _trainer(env_class=Navigation2DEnv, seed: int = 0, **overrides) -> EncoderDecoderTrainer:
    return EncoderDecoderTrainer(env_class, _small_config(**overrides), seed=seed)


def _run(trainer: EncoderDecoderTrainer, replay: TaskReplay, steps: int, seed: int) -> list[dict]:
    """``steps`` more updates after seeding torch's global RNG; the metrics of each."""
    torch.manual_seed(seed)
    history = []
    trainer.train(
        replay,
        trainer.iteration + steps,
        progress=False,
        hooks=[Every(1, lambda step, m: history.append({"step": step, **m.to_dict()}))],
    )
    return history


class TestEncoderDecoderTrainer:
    @pytest.mark.parametrize("env_class", ENV_CLASSES)
    @pytest.mark.parametrize("encoder", ["gru", "mlp", "attention"])
    def test_update_returns_finite_metrics_and_counts_steps(self, env_class, encoder):
        trainer = _trainer(env_class, encoder=encoder)
        replay = _replay(env_class)
        batch = trainer.sample_batch(replay)
        assert batch.shape == (3, 2, 6)  # tasks_per_batch, windows_per_task, L
        assert len(set(batch[keys.TASK_ID][:, 0, 0].tolist())) == 3  # drawn without replacement
        before = [p.detach().clone() for p in trainer.loss.parameters()]
        metrics = trainer.update(batch)
        assert trainer.iteration == 1
        for key in ("loss", "beta", "loss_transition", "loss_reward", "loss_kl", "kl"):
            assert key in metrics, key
        for key, value in metrics.items():
            assert torch.isfinite(value.float()).all(), key
            assert not value.requires_grad, key
        total = sum(v for k, v in metrics.items() if k.startswith("loss_"))
        torch.testing.assert_close(metrics["loss"], total)
        after = list(trainer.loss.parameters())
        assert any(not torch.equal(b, a) for b, a in zip(before, after, strict=True))
        trainer.update(trainer.sample_batch(replay))
        assert trainer.iteration == 2

    def test_all_tasks_when_fewer_than_tasks_per_batch(self):
        trainer = _trainer(tasks_per_batch=16)
        replay = _replay(Navigation2DEnv, num_tasks=4)
        batch = trainer.sample_batch(replay)
        assert sorted(batch[keys.TASK_ID][:, 0, 0].tolist()) == replay.task_ids

    def test_train_on_an_empty_replay_is_named_before_any_update(self):
        # Once "TypeError: 'NoneType' object is not subscriptable", from the first update.
        trainer = _trainer()
        empty = TaskReplay(capacity_per_task=100, context_length=6)
        with pytest.raises(ValueError, match="train's replay holds no transitions; fill it"):
            trainer.train(empty, 5, progress=False)
        assert trainer.iteration == 0

    def test_sample_batch_checks_context_length(self):
        trainer = _trainer(context_length=6)
        with pytest.raises(ValueError, match="replay windows have length 5"):
            trainer.sample_batch(_replay(Navigation2DEnv, L=5))

    def test_beta_warmup(self):
        trainer = _trainer(beta=2.0, beta_warmup_steps=4)
        replay = _replay(Navigation2DEnv)
        history = _run(trainer, replay, 7, seed=0)
        betas = [h["beta"].item() for h in history]
        assert betas == pytest.approx([0.0, 0.5, 1.0, 1.5, 2.0, 2.0, 2.0])
        # beta = 0 at step 0: the KL term does not count yet.
        assert history[0]["loss_kl"].item() == 0.0
        assert history[0]["kl"].item() > 0
        for h in history:
            assert h["loss_kl"].item() == pytest.approx(h["beta"].item() * h["kl"].item(), 1e-5)

    def test_no_warmup(self):
        trainer = _trainer(beta=3.0, beta_warmup_steps=0)
        history = _run(trainer, _replay(Navigation2DEnv), 2, seed=0)
        assert [h["beta"].item() for h in history] == [3.0, 3.0]

    @pytest.mark.parametrize("env_class", ENV_CLASSES)
    def test_resume_is_exact(self, env_class):
        replay = _replay(env_class)
        trainer = _trainer(env_class, seed=3)
        _run(trainer, replay, 5, seed=10)
        # `state_dict` shares the live tensors (as torch's do): snapshot it, as torch.save would.
        checkpoint = copy.deepcopy(trainer.state_dict())
        assert set(checkpoint) == set(CHECKPOINT_KEYS)
        assert checkpoint["iteration"] == 5
        assert checkpoint["family"] == env_class.family.name
        continued = _run(trainer, replay, 5, seed=20)

        resumed = _trainer(env_class, seed=3)
        resumed.load_state_dict(checkpoint)
        assert resumed.iteration == 5
        replayed = _run(resumed, replay, 5, seed=20)
        assert [h["step"] for h in replayed] == list(range(6, 11))
        for a, b in zip(continued, replayed, strict=True):
            assert a.keys() == b.keys()
            for key in a:
                if key == "step":
                    assert a[key] == b[key]
                else:
                    assert torch.equal(a[key], b[key]), (a["step"], key)
        for p, q in zip(trainer.loss.parameters(), resumed.loss.parameters(), strict=True):
            assert torch.equal(p, q)

    def test_resume_restores_the_batch_sampler(self):
        """The task draw follows `trainer.generator`, saved and restored with the checkpoint."""
        replay = _replay(Navigation2DEnv, num_tasks=6)
        trainer = _trainer(tasks_per_batch=2)
        _run(trainer, replay, 3, seed=0)
        checkpoint = copy.deepcopy(trainer.state_dict())
        draws = [trainer.sample_batch(replay)[keys.TASK_ID][:, 0, 0].tolist() for _ in range(5)]
        resumed = _trainer(tasks_per_batch=2)
        resumed.load_state_dict(checkpoint)
        again = [resumed.sample_batch(replay)[keys.TASK_ID][:, 0, 0].tolist() for _ in range(5)]
        assert draws == again

    def test_checkpoint_of_another_family_raises(self):
        checkpoint = _trainer(CartPoleEnv).state_dict()
        trainer = _trainer(Navigation2DEnv)
        with pytest.raises(ValueError, match="'cartpole', not 'navigation2d'"):
            trainer.load_state_dict(checkpoint)

    @pytest.mark.parametrize(
        ("field", "value"),
        [("latent_dim", 5), ("beta", 1.0), ("encoder", "mlp"), ("physics", False)],
    )
    def test_checkpoint_of_another_config_raises(self, field, value):
        checkpoint = _trainer(**{field: value}).state_dict()
        trainer = _trainer()
        with pytest.raises(ValueError, match=f"another config.*'{field}'"):
            trainer.load_state_dict(checkpoint)
        assert trainer.iteration == 0

    @pytest.mark.parametrize("missing", CHECKPOINT_KEYS)
    def test_checkpoint_missing_keys_raise(self, missing):
        checkpoint = _trainer().state_dict()
        del checkpoint[missing]
        with pytest.raises(ValueError, match=f"lacks \\['{missing}'\\]"):
            _trainer().load_state_dict(checkpoint)

    def test_same_seed_same_networks(self):
        a, b, c = _trainer(seed=1), _trainer(seed=1), _trainer(seed=2)
        pa, pb, pc = (list(t.loss.parameters()) for t in (a, b, c))
        assert all(torch.equal(x, y) for x, y in zip(pa, pb, strict=True))
        assert not all(torch.equal(x, y) for x, y in zip(pa, pc, strict=True))

    def test_non_finite_loss_raises(self):
        trainer = _trainer()
        batch = trainer.sample_batch(_replay(Navigation2DEnv))
        batch[keys.NEXT, keys.REWARD][0, 0, 0] = math.nan
        before = [p.detach().clone() for p in trainer.loss.parameters()]
        with pytest.raises(FloatingPointError, match="at step 0"):
            trainer.update(batch)
        assert trainer.iteration == 0
        after = list(trainer.loss.parameters())
        assert all(torch.equal(b, a) for b, a in zip(before, after, strict=True))

    def test_infer(self):
        trainer = _trainer()
        replay = _replay(Navigation2DEnv)
        context = replay.sample_context(3)
        loc, scale = trainer.infer(context)
        assert loc.shape == scale.shape == (4, 3, 3)  # [N, M, Z]
        assert not loc.requires_grad
        assert (scale > 0).all()

    def test_training_reduces_the_loss(self):
        trainer = _trainer(beta_warmup_steps=0, beta=1.0, lr=3e-3)
        replay = _replay(Navigation2DEnv)
        history = _run(trainer, replay, 40, seed=0)
        first = torch.stack([h["reward_error"] for h in history[:5]]).mean()
        last = torch.stack([h["reward_error"] for h in history[-5:]]).mean()
        assert last < first


class TestEncoderDecoderConfig:
    def test_defaults_are_valid_and_round_trip(self):
        config = EncoderDecoderConfig()
        assert EncoderDecoderConfig.from_dict(asdict(config)) == config
        custom = EncoderDecoderConfig.from_dict({"latent_dim": 6, "encoder": "mlp"})
        assert custom.latent_dim == 6
        assert custom.encoder == "mlp"

    def test_from_dict_rejects_unknown_fields(self):
        with pytest.raises(ValueError, match=r"unknown encoder-decoder config fields \['gamma'"):
            EncoderDecoderConfig.from_dict({"gamma": 0.99, "latent_dim": 2})

    @pytest.mark.parametrize(
        ("field", "value"),
        [
            ("latent_dim", 0),
            ("latent_dim", -2),
            ("context_length", 0),
            ("windows_per_task", 0),
            ("tasks_per_batch", 0),
            ("lr", 0.0),
            ("grad_clip", -1.0),
            ("encoder_hidden_dim", 0),
            ("beta", -1.0),
            ("beta_warmup_steps", -1),
            ("alpha_transition", -0.1),
            ("alpha_reward", -0.1),
            ("alpha_intra", -0.1),
            ("alpha_inter", -0.1),
            ("sigma", -0.5),
            ("min_context_length", 0),
            ("min_context_length", 33),  # longer than the default context_length, 32
        ],
    )
    def test_invalid_values_raise(self, field, value):
        with pytest.raises(ValueError, match=f"{field}={value}"):
            EncoderDecoderConfig.from_dict({field: value})
        with pytest.raises(ValueError, match=f"{field}={value}"):
            EncoderDecoderConfig(**{field: value})

    @pytest.mark.parametrize("field", ["beta", "alpha_transition", "sigma", "lr", "grad_clip"])
    def test_nan_values_raise(self, field):
        # nan compares false with everything, so "not < 0" alone would let it through.
        with pytest.raises(ValueError, match=f"{field}=nan"):
            EncoderDecoderConfig.from_dict({field: math.nan})

    def test_unknown_encoder_fails_at_construction(self):
        with pytest.raises(ValueError, match="unknown encoder kind"):
            EncoderDecoderTrainer(Navigation2DEnv, _small_config(encoder="lstm"))
