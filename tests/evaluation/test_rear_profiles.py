"""Highway-Merging-v0's rear-acceleration profiles and error: the p-law, masks, bad input."""

from __future__ import annotations

import math

import matplotlib.pyplot as plt
import pytest
import torch

from metadreamer_rl.algorithms import EncoderDecoderConfig, EncoderDecoderTrainer
from metadreamer_rl.evaluation.rear_profiles import (
    DEFAULT_ACTIONS,
    DEFAULT_P_VALUES,
    profile_agreement,
    rear_acceleration_error,
    rear_acceleration_profiles,
)
from metadreamer_rl.families import Navigation2DEnv
from metadreamer_rl.families.highway_merge import HIGHWAY_MERGE_V0, HighwayMergeV0Env
from metadreamer_rl.families.highway_merge.decoder import VehicleKinematicsTransition
from metadreamer_rl.modules import ContextDecoder
from metadreamer_rl.plotting import plot_rear_acceleration_profiles

SMALL = {"latent_dim": 3, "context_length": 8, "encoder_hidden_dim": 16, "decoder_hidden_dim": 16}


@pytest.fixture(scope="module")
def profiles():
    trainer = EncoderDecoderTrainer(HighwayMergeV0Env, EncoderDecoderConfig(**SMALL), seed=0)
    return _profiles(trainer, context_rollouts=2, context_windows=2, seed=0)


def _profiles(trainer, **kwargs):
    context_length = trainer.config.context_length
    return rear_acceleration_profiles(
        trainer.encoder, trainer.decoder, context_length=context_length, **kwargs
    )


def test_shapes_follow_the_tasks_and_actions(profiles):
    n, T = len(DEFAULT_P_VALUES), len(DEFAULT_ACTIONS)
    assert profiles["p"] == list(DEFAULT_P_VALUES)
    assert profiles["p_between"] == [-0.75, -0.25, 0.25, 0.75]
    assert len(profiles["ego_acc"]) == T
    for name, rows in (("true", n), ("real", n), ("imagined", n - 1)):
        assert len(profiles[name]) == rows, name
        assert all(len(r) == T for r in profiles[name]), name


def test_the_simulator_rear_vehicle_follows_p_times_the_ego(profiles):
    shown = 0
    for p, row in zip(profiles["p"], profiles["true"], strict=True):
        for ego, rear in zip(profiles["ego_acc"], row, strict=True):
            if not math.isnan(rear):
                assert rear == pytest.approx(p * ego, abs=1e-4)
                shown += 1
    assert shown >= len(profiles["p"]) * 3  # most decisions of the scripted trajectory count


def test_decoder_curves_are_shown_where_every_real_task_shows_its_rear_model(profiles):
    shown = [all(not math.isnan(row[t]) for row in profiles["true"]) for t in range(5)]
    for row in profiles["real"] + profiles["imagined"]:
        assert [not math.isnan(value) for value in row] == shown
        assert all(abs(v) <= 3.0 + 1e-4 for v in row if not math.isnan(v))  # pattern (c)


def test_other_families_and_bad_arguments_are_refused():
    trainer = EncoderDecoderTrainer(HighwayMergeV0Env, EncoderDecoderConfig(**SMALL))
    with pytest.raises(ValueError, match="highway_merge_v0"):
        _profiles(EncoderDecoderTrainer(Navigation2DEnv, EncoderDecoderConfig()))
    with pytest.raises(ValueError, match="increasing"):
        _profiles(trainer, p_values=(0.5, -0.5))
    with pytest.raises(ValueError, match="increasing"):
        _profiles(trainer, p_values=(0.5,))
    with pytest.raises(ValueError, match="actions"):
        _profiles(trainer, actions=("brake",))
    with pytest.raises(ValueError, match="outside"):
        _profiles(trainer, p_values=(-2.0, 0.0))


def test_plot_draws_one_panel_per_model(profiles):
    fig = plot_rear_acceleration_profiles({"a": profiles, "b": profiles})
    axes = fig.get_axes()
    assert [ax.get_title() for ax in axes] == ["a", "b"]
    # ego + 5 simulator + 5 real + 4 imagined lines per panel
    assert len(axes[0].get_lines()) == 1 + 5 + 5 + 4
    plt.close(fig)
    with pytest.raises(ValueError, match="no profiles"):
        plot_rear_acceleration_profiles({})
    assert torch.isfinite(torch.tensor(profiles["ego_acc"])).all()


class _ConstantSpeeds(torch.nn.Module):
    """A transition that predicts zero acceleration for every vehicle (speeds held)."""

    def __init__(self) -> None:
        super().__init__()
        self.kinematics = VehicleKinematicsTransition(latent_dim=SMALL["latent_dim"])

    def forward(self, observation, action, latent):
        return self.kinematics.integrate(observation, torch.zeros(*observation.shape[:-1], 5, 2))


def _error(trainer, decoder=None, **kwargs):
    return rear_acceleration_error(
        trainer.encoder,
        decoder if decoder is not None else trainer.decoder,
        context_length=trainer.config.context_length,
        **{"num_tasks": 3, "rollouts_per_task": 2, "context_windows": 2, **kwargs},
    )


def test_rear_error_of_held_speeds_is_the_mean_rear_acceleration():
    trainer = EncoderDecoderTrainer(HighwayMergeV0Env, EncoderDecoderConfig(**SMALL), seed=0)
    held = ContextDecoder(_ConstantSpeeds(), trainer.decoder.reward)
    result = _error(trainer, held)
    assert result["rear_acc_samples"] > 0
    assert result["rear_acc_mean_abs"] > 0.05  # random actions move the rear vehicle
    # Predicting no acceleration errs by exactly what the vehicles accelerate.
    assert result["rear_acc_error"] == pytest.approx(result["rear_acc_mean_abs"], abs=1e-4)
    assert result["ego_acc_error"] > 0.5  # accelerate / decelerate are +-1.5 m/s^2
    # An untrained decoder errs elsewhere; the same seed gives the same numbers.
    untrained = _error(trainer)
    assert untrained["rear_acc_error"] != pytest.approx(result["rear_acc_error"])
    assert _error(trainer) == untrained


def test_rear_error_scores_tasks_other_than_the_meta_training_draw(monkeypatch):
    drawn = []
    original = HIGHWAY_MERGE_V0.sample_uniform  # bound before the class is patched

    def recording(family, num, **kwargs):
        tasks = original(num, **kwargs)
        drawn.append(tasks.factors)
        return tasks

    monkeypatch.setattr(type(HIGHWAY_MERGE_V0), "sample_uniform", recording)
    _error(EncoderDecoderTrainer(HighwayMergeV0Env, EncoderDecoderConfig(**SMALL)), seed=0)
    assert len(drawn) == 1
    assert not torch.allclose(drawn[0], original(3, seed=0).factors)


def test_rear_error_refuses_other_families_and_empty_sizes():
    with pytest.raises(ValueError, match="highway_merge_v0"):
        _error(EncoderDecoderTrainer(Navigation2DEnv, EncoderDecoderConfig()))
    trainer = EncoderDecoderTrainer(HighwayMergeV0Env, EncoderDecoderConfig(**SMALL))
    for sizes in ({"num_tasks": 0}, {"rollouts_per_task": 0}):
        with pytest.raises(ValueError, match="must be positive"):
            _error(trainer, **sizes)


def test_agreement_of_hand_made_profiles():
    nan = float("nan")
    profiles = {
        "ego_acc": [-1.5, 1.5, 0.0],
        "p": [-1.0, 1.0],
        "true": [[1.5, -1.5, nan], [-1.5, 1.5, nan]],
        "real": [[1.0, -1.5, nan], [-1.5, 1.0, nan]],  # errors 0.5, 0, 0, 0.5
        "p_between": [0.0],
        "imagined": [[0.25, 2.0, nan]],  # law 0: errors 0.25, 2; the second is above both
    }
    agreement = profile_agreement(profiles)
    assert agreement["real_error"] == pytest.approx(0.25)
    assert agreement["interpolated_error"] == pytest.approx(1.125)
    assert agreement["interpolated_between"] == pytest.approx(0.5)
    profiles["imagined"] = [[nan, nan, nan]]
    with pytest.raises(ValueError, match="no decision"):
        profile_agreement(profiles)
