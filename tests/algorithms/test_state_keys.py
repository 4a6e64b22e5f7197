"""The trainers' contracts (`Trainer`, `MetaTrainer`) and checkpoint keys declared once."""

from __future__ import annotations

import pytest
from tensordict import TensorDictBase
from test_encoder_decoder import _replay as encoder_decoder_replay
from test_encoder_decoder import _trainer as encoder_decoder_trainer
from test_maml import tiny_trainer as maml_trainer
from test_metadreamer import make_trainer as metadreamer_trainer
from test_pearl import make_trainer as pearl_trainer

from metadreamer_rl.algorithms import MetaTrainer, Trainer, train_until
from metadreamer_rl.families import Navigation2DEnv


@pytest.mark.parametrize(
    "make", [encoder_decoder_trainer, maml_trainer, metadreamer_trainer, pearl_trainer]
)
def test_the_state_dict_holds_exactly_the_declared_state_keys(make):
    trainer = make()
    keys = type(trainer).STATE_KEYS
    assert tuple(trainer.state_dict()) == keys
    state = trainer.state_dict()
    del state[keys[-1]]
    with pytest.raises(ValueError, match=rf"lacks \['{keys[-1]}'\]"):
        trainer.load_state_dict(state)


@pytest.mark.parametrize(
    ("make", "old", "new"),
    [
        (maml_trainer, "real_transitions", "real_frames"),
        (metadreamer_trainer, "policy_updates", "updates"),
    ],
)
def test_a_checkpoint_from_before_the_counters_had_one_name_still_loads(make, old, new):
    trainer = make()
    trainer.pretrain()
    trainer.train_iteration()
    state = trainer.state_dict()
    state[old] = state.pop(new)  # as written before the rename
    again = make()
    again.load_state_dict(state)
    assert getattr(again, new) == getattr(trainer, new) > 0
    assert not hasattr(again, old)


@pytest.mark.parametrize("make", [maml_trainer, metadreamer_trainer, pearl_trainer])
def test_the_meta_rl_trainers_meet_the_contract(make):
    trainer = make()
    assert isinstance(trainer, MetaTrainer)
    assert (trainer.iteration, trainer.updates) == (0, 0)
    trainer.pretrain()
    trainer.pretrain()  # idempotent
    assert isinstance(trainer.train_iteration(), TensorDictBase)
    assert trainer.iteration == 1
    assert trainer.real_frames > 0
    assert trainer.updates > 0


def test_the_encoder_decoder_trainer_is_a_trainer_run_by_the_one_loop():
    trainer = encoder_decoder_trainer()
    assert isinstance(trainer, Trainer)
    assert not isinstance(trainer, MetaTrainer)  # no real-data counters or meta-test
    with pytest.raises(RuntimeError, match="no replay"):
        trainer.train_iteration()
    trainer.replay = encoder_decoder_replay(Navigation2DEnv)
    metrics = train_until(trainer.train_iteration, lambda: trainer.iteration, 3, progress=False)
    assert trainer.iteration == 3
    assert isinstance(metrics, TensorDictBase)
    assert "loss" in metrics
