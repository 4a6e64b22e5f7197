"""Highway-Merging-v0's rear-acceleration profiles: the simulator's p-law, masks, bad input."""

from __future__ import annotations

import math

import matplotlib.pyplot as plt
import pytest
import torch

from metadreamer_rl.algorithms import EncoderDecoderConfig, EncoderDecoderTrainer
from metadreamer_rl.evaluation.rear_profiles import (
    DEFAULT_ACTIONS,
    DEFAULT_P_VALUES,
    rear_acceleration_profiles,
)
from metadreamer_rl.families import Navigation2DEnv
from metadreamer_rl.families.highway_merge import HighwayMergeV0Env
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
