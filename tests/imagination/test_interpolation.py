"""Meta-imagination (Eq. 2): instances, active dimensions and the three kinds of imaginary task."""

from __future__ import annotations

import pytest
import torch

from metadreamer_rl.imagination import (
    ImaginedLatents,
    active_dimensions,
    interpolate_latents,
    latent_instances,
)

ACTIVE_2_OF_3 = torch.tensor([True, False, True])  # dims 0 and 2 active, dim 1 inactive


def _rows(latents: torch.Tensor) -> set[tuple[float, ...]]:
    return {tuple(round(v, 6) for v in row) for row in latents.tolist()}


def _grid_2x2() -> torch.Tensor:
    """Real tasks on a 2x2 grid in dims 0 and 2; dim 1 (inactive) holds encoder noise."""
    return torch.tensor(
        [
            [0.0, 0.03, 0.0],
            [0.0, -0.02, 2.0],
            [1.0, 0.01, 0.0],
            [1.0, 0.05, 2.0],
        ]
    )


class TestInterpolateLatents:
    def test_hand_worked_2x2_grid(self):
        # D = 2 on each active dim: values {0, 0.5, 1} on dim 0 and {0, 1, 2} on dim 2.
        # 3 x 3 = 9 combinations; the 4 all-real ones are the real tasks themselves, so no
        # recombined task; exactly one coordinate interpolated: 4 hybrids; both: 1 interpolated.
        out = interpolate_latents(_grid_2x2(), ACTIVE_2_OF_3, density=2, noise=0.0)
        assert isinstance(out, ImaginedLatents)
        assert len(out) == 5
        assert out.kinds.count("recombined") == 0
        assert out.kinds.count("hybrid") == 4
        assert out.kinds.count("interpolated") == 1
        assert out.of_kind("recombined").shape == (0, 3)
        assert _rows(out.of_kind("hybrid")) == {
            (0.0, 0.0, 1.0),
            (1.0, 0.0, 1.0),
            (0.5, 0.0, 0.0),
            (0.5, 0.0, 2.0),
        }
        assert _rows(out.of_kind("interpolated")) == {(0.5, 0.0, 1.0)}
        # Cartesian-product order: dim 0 outermost, values ascending.
        expected = torch.tensor(
            [
                [0.0, 0.0, 1.0],
                [0.5, 0.0, 0.0],
                [0.5, 0.0, 1.0],
                [0.5, 0.0, 2.0],
                [1.0, 0.0, 1.0],
            ]
        )
        torch.testing.assert_close(out.latents, expected)
        assert out.kinds == ("hybrid", "hybrid", "interpolated", "hybrid", "hybrid")

    def test_inactive_dims_are_exactly_zero(self):
        out = interpolate_latents(_grid_2x2(), ACTIVE_2_OF_3, density=3, noise=0.05)
        assert len(out) > 0
        assert torch.equal(out.latents[:, 1], torch.zeros(len(out)))

    def test_diagonal_gives_recombined_tasks(self):
        # Real tasks (0, 0) and (1, 1): the off-diagonal corners are new combinations.
        z = torch.tensor([[0.0, 0.0], [1.0, 1.0]])
        out = interpolate_latents(z, torch.tensor([True, True]), density=2, noise=0.0)
        assert _rows(out.of_kind("recombined")) == {(0.0, 1.0), (1.0, 0.0)}
        assert _rows(out.of_kind("hybrid")) == {(0.0, 0.5), (1.0, 0.5), (0.5, 0.0), (0.5, 1.0)}
        assert _rows(out.of_kind("interpolated")) == {(0.5, 0.5)}
        assert len(out) == 9 - 2  # every combination but the two real tasks

    def test_three_instances_on_one_dim(self):
        # One active dim, real values -1, 0, 2 (3 x 1 tasks); D = 4 between each pair.
        z = torch.tensor([[-1.0, 0.3], [0.0, -0.1], [2.0, 0.2]])
        out = interpolate_latents(z, torch.tensor([True, False]), density=4, noise=0.0)
        assert set(out.kinds) == {"interpolated"}  # all-real values are all real tasks
        expected = [-0.75, -0.5, -0.25, 0.5, 1.0, 1.5]
        torch.testing.assert_close(out.latents[:, 0], torch.tensor(expected))
        assert torch.equal(out.latents[:, 1], torch.zeros(6))

    def test_3x1_grid_recombined_with_a_second_factor(self):
        # Dim 0 takes 3 values, dim 1 two; the real tasks use only 3 of the 6 combinations.
        z = torch.tensor([[0.0, 0.0], [1.0, 1.0], [2.0, 0.0]])
        out = interpolate_latents(z, torch.tensor([True, True]), density=2, noise=0.0)
        assert _rows(out.of_kind("recombined")) == {(0.0, 1.0), (1.0, 0.0), (2.0, 1.0)}
        # dim 0: {0, .5, 1, 1.5, 2} (5), dim 1: {0, .5, 1} (3); 15 in all, 3 real.
        assert len(out) == 12
        assert out.kinds.count("interpolated") == 2  # (0.5, 0.5), (1.5, 0.5)
        assert out.kinds.count("hybrid") == 12 - 3 - 2

    def test_per_dimension_density(self):
        out = interpolate_latents(_grid_2x2(), ACTIVE_2_OF_3, density=[2, 4], noise=0.0)
        # dim 0: {0, .5, 1}; dim 2: {0, .5, 1, 1.5, 2}. 15 combinations, 4 real.
        assert len(out) == 11
        assert _rows(out.of_kind("interpolated")) == {
            (0.5, 0.0, 0.5),
            (0.5, 0.0, 1.0),
            (0.5, 0.0, 1.5),
        }
        assert out.kinds.count("hybrid") == 11 - 3

    def test_density_one_keeps_only_real_values(self):
        z = torch.tensor([[0.0, 0.0], [1.0, 1.0]])
        out = interpolate_latents(z, torch.tensor([True, True]), density=1, noise=0.0)
        assert set(out.kinds) == {"recombined"}
        assert _rows(out.latents) == {(0.0, 1.0), (1.0, 0.0)}

    def test_tasks_sharing_a_factor_value_are_one_instance(self):
        # Tasks with the same factor land close together, not exactly on one value.
        z = torch.tensor([[0.0, 0.02], [0.04, 1.0], [1.0, -0.03], [0.97, 1.02]])
        out = interpolate_latents(z, torch.tensor([True, True]), density=2, tolerance=0.1, noise=0)
        assert len(out) == 5  # as for an exact 2x2 grid
        assert out.kinds.count("recombined") == 0
        centre = out.of_kind("interpolated")[0]
        torch.testing.assert_close(centre, torch.tensor([0.5025, 0.5025]))

    @pytest.mark.parametrize(
        ("kinds", "count"),
        [
            (["hybrid"], 4),
            (["interpolated"], 1),
            (["recombined"], 2),
            (["recombined", "interpolated"], 3),
            ([], 0),
        ],
    )
    def test_kinds_filter(self, kinds, count):
        z = torch.tensor([[0.0, 0.0], [1.0, 1.0]])
        out = interpolate_latents(z, torch.tensor([True, True]), density=2, noise=0.0, kinds=kinds)
        assert len(out) == count
        assert set(out.kinds) == set(kinds)
        assert out.latents.shape == (count, 2)
        full = interpolate_latents(z, torch.tensor([True, True]), density=2, noise=0.0)
        for kind in kinds:
            torch.testing.assert_close(out.of_kind(kind), full.of_kind(kind))

    def test_noise_perturbs_only_interior_points(self):
        z = torch.tensor([[0.0, 0.0], [1.0, 1.0]])
        active = torch.tensor([True, True])
        clean = interpolate_latents(z, active, density=2, noise=0.0)
        noisy = interpolate_latents(
            z, active, density=2, noise=0.05, generator=torch.Generator().manual_seed(0)
        )
        assert noisy.kinds == clean.kinds
        real_value = (clean.latents == 0) | (clean.latents == 1)
        # Real instance values (lambda = 0 or 1) are kept exactly ...
        assert torch.equal(noisy.latents[real_value], clean.latents[real_value])
        torch.testing.assert_close(noisy.of_kind("recombined"), clean.of_kind("recombined"))
        # ... interior points move, a little, and stay between their instances.
        interior = noisy.latents[~real_value]
        assert (interior != 0.5).all()
        assert ((interior - 0.5).abs() < 0.5).all()

    def test_noise_is_seeded(self):
        z, active = _grid_2x2(), ACTIVE_2_OF_3

        def run(seed: int) -> torch.Tensor:
            generator = torch.Generator().manual_seed(seed)
            return interpolate_latents(z, active, density=3, noise=0.02, generator=generator)

        torch.manual_seed(0)
        a = run(1).latents
        torch.manual_seed(99)  # the global RNG plays no part
        b = run(1).latents
        assert torch.equal(a, b)
        assert not torch.equal(a, run(2).latents)

    def test_error_no_active_dim(self):
        with pytest.raises(ValueError, match="no active latent dimension"):
            interpolate_latents(_grid_2x2(), torch.zeros(3, dtype=torch.bool))

    @pytest.mark.parametrize(
        ("latents", "active"),
        [
            (torch.zeros(4), torch.tensor([True])),  # latents not [N, Z]
            (torch.zeros(2, 4, 3), ACTIVE_2_OF_3),
            (torch.zeros(4, 3), torch.tensor([True, False])),  # active not [Z]
        ],
    )
    def test_error_wrong_shapes(self, latents, active):
        with pytest.raises(ValueError, match="task_latents must be"):
            interpolate_latents(latents, active)

    @pytest.mark.parametrize("density", [0, -1, [2], [2, 2, 2], [2, 0]], ids=str)
    def test_error_bad_density(self, density):
        with pytest.raises(ValueError, match="density"):
            interpolate_latents(_grid_2x2(), ACTIVE_2_OF_3, density=density)

    def test_error_unknown_kind(self):
        with pytest.raises(ValueError, match="unknown kinds"):
            interpolate_latents(_grid_2x2(), ACTIVE_2_OF_3, kinds=["hybrid", "extrapolated"])
        out = interpolate_latents(_grid_2x2(), ACTIVE_2_OF_3, noise=0.0)
        with pytest.raises(ValueError, match="unknown kind"):
            out.of_kind("extrapolated")


class TestLatentInstances:
    def test_merges_values_within_tolerance(self):
        values = torch.tensor([1.02, 0.0, 2.0, 0.98, 0.05, 1.0])
        instances = latent_instances(values, tolerance=0.1)
        torch.testing.assert_close(instances, torch.tensor([0.025, 1.0, 2.0]))

    def test_distinct_values_kept_sorted(self):
        values = torch.tensor([3.0, -1.0, 0.5])
        torch.testing.assert_close(
            latent_instances(values, tolerance=0.1), torch.tensor([-1.0, 0.5, 3.0])
        )

    def test_zero_tolerance_merges_only_equal_values(self):
        values = torch.tensor([0.0, 0.0, 0.01])
        torch.testing.assert_close(
            latent_instances(values, tolerance=0.0), torch.tensor([0.0, 0.01])
        )

    def test_runs_chain(self):
        # Neighbours closer than the tolerance merge, even if the ends of the run are not.
        values = torch.tensor([0.0, 0.08, 0.16, 0.24])
        torch.testing.assert_close(latent_instances(values, tolerance=0.1), torch.tensor([0.12]))

    def test_single_value(self):
        torch.testing.assert_close(
            latent_instances(torch.tensor([0.7]), tolerance=0.1), torch.tensor([0.7])
        )


class TestActiveDimensions:
    def test_flags_dims_with_kl_above_threshold(self):
        # Dim 0 spreads the tasks (KL well above 0.1), dim 1 sits at the prior (KL 0),
        # dim 2 is narrow (KL = -log 0.5 + 0.5 * (0.25 - 1) = 0.318 per task).
        loc = torch.tensor([[-2.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
        scale = torch.tensor([[0.1, 1.0, 0.5], [0.1, 1.0, 0.5]])
        active = active_dimensions(loc, scale, kl_threshold=0.1)
        assert active.dtype == torch.bool
        assert active.tolist() == [True, False, True]
        assert active_dimensions(loc, scale, kl_threshold=0.5).tolist() == [True, False, False]

    def test_mean_over_posteriors(self):
        # KL 0 for one row and 0.5 for the other (loc 1, scale 1): mean 0.25.
        loc = torch.tensor([[0.0], [1.0]])
        scale = torch.ones(2, 1)
        assert active_dimensions(loc, scale, kl_threshold=0.2).tolist() == [True]
        assert active_dimensions(loc, scale, kl_threshold=0.3).tolist() == [False]

    @pytest.mark.parametrize(
        ("loc", "scale"),
        [
            (torch.zeros(4, 3), torch.ones(4, 2)),
            (torch.zeros(3), torch.ones(3)),
            (torch.zeros(2, 4, 3), torch.ones(2, 4, 3)),
        ],
    )
    def test_wrong_shapes_raise(self, loc, scale):
        with pytest.raises(ValueError, match=r"must both be \[N, Z\]"):
            active_dimensions(loc, scale)

    def test_feeds_interpolation(self):
        loc = torch.tensor([[-1.0, 0.0], [1.0, 0.0]])
        scale = torch.tensor([[0.2, 1.0], [0.2, 1.0]])
        out = interpolate_latents(loc, active_dimensions(loc, scale), density=2, noise=0.0)
        torch.testing.assert_close(out.latents, torch.tensor([[0.0, 0.0]]))
        assert out.kinds == ("interpolated",)
