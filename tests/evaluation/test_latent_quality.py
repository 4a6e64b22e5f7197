"""The in-run latent quality: read-out error, its mean-predictor reference and the latent gap."""

from __future__ import annotations

import pytest
import torch

from metadreamer_rl.evaluation.latent_quality import latent_quality, task_identification
from metadreamer_rl.families.navigation2d import NAVIGATION2D

TRAIN = NAVIGATION2D.grid([4, 2]).factors
TEST = torch.tensor([[0.5, 1.0], [-1.0, 0.5]])


def _latents(factors: torch.Tensor) -> torch.Tensor:
    """An affine, invertible embedding of the goal in 3 dimensions."""
    matrix = torch.tensor([[1.0, 0.5, -2.0], [0.0, 3.0, 1.0]])
    return factors @ matrix + torch.tensor([0.3, -1.0, 2.0])


def test_an_affine_latent_reads_out_exactly_and_lands_on_its_own_z():
    out = latent_quality(NAVIGATION2D, _latents(TRAIN), TRAIN, _latents(TEST), TEST, _latents(TEST))
    assert out["readout_error"] == pytest.approx(0.0, abs=1e-6)
    assert out["latent_gap"] == pytest.approx(0.0, abs=1e-9)


def test_the_mean_predictor_and_the_gap_by_hand():
    # Normalised factors: x / 2 and y - 1; the training mean is (0, 0).
    expected_mean = torch.tensor([[0.25, 0.0], [-0.5, -0.5]]).norm(dim=-1).mean()
    own = _latents(TEST)
    off = own + torch.tensor([[1.0, 0.0, 0.0], [0.0, 2.0, 0.0]])  # 1 and 2 away
    out = latent_quality(NAVIGATION2D, _latents(TRAIN), TRAIN, off, TEST, own)
    assert out["readout_error_mean"] == pytest.approx(float(expected_mean))
    between = torch.pdist(_latents(TRAIN).double()).mean()
    assert out["latent_gap"] == pytest.approx(1.5 / float(between))
    assert out["readout_error"] > 0


def test_a_constant_latent_knows_no_more_than_the_mean():
    out = latent_quality(NAVIGATION2D, _latents(TRAIN), TRAIN, torch.zeros(2, 3) + 7, TEST)
    assert "latent_gap" not in out
    assert out["readout_error"] > out["readout_error_mean"]


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        ({"train_latents": torch.zeros(8)}, "train_latents must be a non-empty 2-d"),
        ({"test_latents": torch.full((2, 3), float("nan"))}, "test_latents holds non-finite"),
        ({"test_factors": TEST[:1]}, "one row per task"),
        ({"test_own_latents": torch.zeros(2, 4)}, "test_own_latents must be shaped"),
    ],
)
def test_bad_input_is_named(arguments, message):
    kwargs = {
        "train_latents": _latents(TRAIN),
        "train_factors": TRAIN,
        "test_latents": _latents(TEST),
        "test_factors": TEST,
        "test_own_latents": None,
        **arguments,
    }
    with pytest.raises(ValueError, match=message):
        latent_quality(NAVIGATION2D, **kwargs)


def test_task_identification_counts_probes_nearest_their_own_task():
    reference = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    # Row 0 lands by its own task; rows 1 and 2 land by each other's.
    probes = torch.tensor([[0.1, 0.0], [0.0, 0.9], [0.9, 0.1]])
    assert task_identification(reference, probes) == pytest.approx(1 / 3)
    assert task_identification(reference, reference + 0.01) == 1.0
    # A memorising encoder: fresh episodes of every task give one and the same z.
    assert task_identification(reference, torch.full((3, 2), 0.2)) == pytest.approx(1 / 3)


@pytest.mark.parametrize(
    ("reference", "probes"),
    [(torch.zeros(3, 2), torch.zeros(3, 3)), (torch.zeros(1, 2), torch.zeros(1, 2))],
    ids=["shapes", "one-task"],
)
def test_task_identification_refuses_bad_shapes(reference, probes):
    with pytest.raises(ValueError, match=r"\[N, Z\] with N >= 2"):
        task_identification(reference, probes)
