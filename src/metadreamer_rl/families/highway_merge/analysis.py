"""Highway-Merging-v0's analysis: the rear vehicle's acceleration, as a figure and a number.

Its `MetaEnv.analysis` module, in the experiments' layer.
"""

from __future__ import annotations

import json
from pathlib import Path

from tensordict import TensorDictBase

from metadreamer_rl.algorithms import EncoderDecoderTrainer
from metadreamer_rl.evaluation.rear_profiles import (
    rear_acceleration_error,
    rear_acceleration_profiles,
)
from metadreamer_rl.plotting import plot_rear_acceleration_profiles, save_figure

__all__ = [
    "PROFILES_FILE",
    "PROFILES_PLOT",
    "encoder_decoder_figures",
    "encoder_decoder_metrics",
]

PROFILES_FILE = "rear_profiles.json"
"""A v0 run's `rear_acceleration_profiles`..."""
PROFILES_PLOT = "rear_acceleration_profiles.png"
"""...and their plot."""


def encoder_decoder_figures(
    trainer: EncoderDecoderTrainer, context: TensorDictBase, run_dir: Path, seed: int
) -> None:
    """Writes the real and interpolated tasks' profiles and their plot."""
    del context  # the profiles draw their own contexts from the real environment
    profiles = rear_acceleration_profiles(
        trainer.encoder,
        trainer.decoder,
        context_length=trainer.config.context_length,
        seed=seed,
    )
    (run_dir / PROFILES_FILE).write_text(json.dumps(profiles))
    save_figure(plot_rear_acceleration_profiles({run_dir.name: profiles}), run_dir / PROFILES_PLOT)


def encoder_decoder_metrics(trainer: EncoderDecoderTrainer, seed: int) -> dict[str, float]:
    """The decoder's rear- and ego-acceleration errors on held-out tasks, and ``|a_rear|``.

    See `rear_acceleration_error`; its sample count is left out (not a metric to average).
    """
    errors = rear_acceleration_error(
        trainer.encoder,
        trainer.decoder,
        context_length=trainer.config.context_length,
        seed=seed,
    )
    return {name: value for name, value in errors.items() if name != "rear_acc_samples"}
