"""The trainers' contract: `MetaTrainer`, and checkpoint keys declared once as ``STATE_KEYS``."""

from __future__ import annotations

import pytest
from tensordict import TensorDictBase
from test_encoder_decoder import _trainer as encoder_decoder_trainer
from test_maml import tiny_trainer as maml_trainer
from test_metadreamer import make_trainer as metadreamer_trainer
from test_pearl import make_trainer as pearl_trainer

from metadreamer_rl.algorithms import MetaTrainer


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
