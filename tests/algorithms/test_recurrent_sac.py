"""Recurrent SAC: config checks, collection, updates, meta-test and exact resumption."""

from __future__ import annotations

import copy

import pytest
import torch

from metadreamer_rl import keys
from metadreamer_rl.algorithms import MetaTrainer, RecurrentSACConfig, RecurrentSACTrainer
from metadreamer_rl.families import make_meta_env
from metadreamer_rl.families.cartpole import CARTPOLE
from metadreamer_rl.families.navigation2d import NAVIGATION2D
from metadreamer_rl.modules.history import PREV_ACTION

torch.set_num_threads(1)
TINY = {
    "iterations": 3,
    "history_dim": 8,
    "hidden_dim": 16,
    "num_layers": 1,
    "initial_episodes": 1,
    "updates_per_iteration": 2,
    "batch_sequences": 2,
}


def make_trainer(family=NAVIGATION2D, seed=0, **overrides) -> RecurrentSACTrainer:
    config = RecurrentSACConfig(**{**TINY, **overrides})
    return RecurrentSACTrainer(family.grid([2, 1]), config, seed=seed)


class TestConfig:
    @pytest.mark.parametrize(
        ("field", "value"),
        [("history_dim", 0), ("batch_sequences", -1), ("gamma", 1.5), ("lr", 0.0)],
    )
    def test_bad_values_are_named(self, field, value):
        with pytest.raises(ValueError, match=field):
            RecurrentSACConfig(**{field: value})

    def test_unknown_fields_are_named(self):
        with pytest.raises(ValueError, match="gru_size"):
            RecurrentSACConfig.from_dict({"gru_size": 3})


@pytest.mark.parametrize("family", [NAVIGATION2D, CARTPOLE], ids=["navigation2d", "cartpole"])
def test_an_iteration_collects_whole_sequences_and_updates_every_network(family):
    trainer = make_trainer(family)
    assert isinstance(trainer, MetaTrainer)
    trainer.pretrain()
    T = trainer.env_class.horizon
    assert (trainer.real_frames, trainer.stored) == (2 * T, 2)
    before = copy.deepcopy(trainer.networks.state_dict())
    metrics = trainer.train_iteration()
    assert (trainer.real_frames, trainer.updates, trainer.iteration) == (4 * T, 2, 1)
    assert torch.isfinite(metrics["loss_qvalue"])
    assert "real_return" in metrics
    changed = {
        name.split(".")[0]
        for name, value in trainer.networks.state_dict().items()
        if not torch.equal(value, before[name])
    }
    assert changed == {"history", "loss"}  # the GRU learns too, through the critic's loss
    stored = trainer.replay.get(torch.arange(4))
    assert stored.shape == (4, T)
    assert bool(stored.get("is_init")[:, 0].all())  # every sequence starts an episode
    assert PREV_ACTION in stored


def test_meta_test_runs_its_episodes_from_reset_states_and_is_seeded():
    trainer = make_trainer(eval_episodes=3)
    trainer.train_iteration()
    tasks = NAVIGATION2D.grid([3, 1])
    result = trainer.evaluate(tasks, seed=2)
    assert result.returns.shape == (3, 3)
    assert torch.equal(result.returns, trainer.evaluate(tasks, seed=2).returns)
    starts = [make_meta_env(tasks, seed=2).reset()[keys.OBSERVATION]]
    torch.testing.assert_close(result.last_episode[:, 0][keys.OBSERVATION], starts[0])
    assert trainer.evaluate_prior(tasks).returns.shape == (3, 1)


class TestResume:
    def test_resumed_iteration_is_bit_identical(self):
        trainer = make_trainer(CARTPOLE)
        trainer.train_iteration()
        state = copy.deepcopy(trainer.state_dict())
        trainer.train_iteration()
        expected = trainer.networks.state_dict()

        resumed = make_trainer(CARTPOLE, seed=1)  # other weights: all must come from the state
        resumed.load_state_dict(state)
        resumed.train_iteration()
        for name, value in expected.items():
            assert torch.equal(resumed.networks.state_dict()[name], value), name
        assert resumed.real_frames == trainer.real_frames

    def test_state_of_another_config_or_family_is_refused(self):
        state = make_trainer().state_dict()
        with pytest.raises(ValueError, match="history_dim"):
            make_trainer(history_dim=4).load_state_dict(state)
        with pytest.raises(ValueError, match="family"):
            make_trainer(family=CARTPOLE).load_state_dict(state)
        with pytest.raises(ValueError, match="lacks"):
            make_trainer().load_state_dict({"config": state["config"]})
