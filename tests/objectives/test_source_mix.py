"""One SAC loss call on mixed sources equals the weighted sum of the per-source means."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs import TransformedEnv

from metadreamer_rl import keys
from metadreamer_rl.collectors import LatentContext
from metadreamer_rl.families import CartPoleEnv, Navigation2DEnv
from metadreamer_rl.modules.actor_critic import (
    make_discrete_sac_agent,
    make_sac_agent,
    make_sac_loss,
)
from metadreamer_rl.objectives import weighted_sources

torch.set_num_threads(1)

Z = 3
TERMS = ("loss_actor", "loss_qvalue", "loss_alpha")


def _objective_and_sources(env_class, discrete, sizes):
    """A SAC loss and one rollout per source (rows flattened), each with an extra key of its own."""
    torch.manual_seed(0)
    factory = make_discrete_sac_agent if discrete else make_sac_agent
    actor, qvalue = factory(env_class, latent_dim=Z, hidden_dim=16)
    objective = make_sac_loss(actor, qvalue, discrete=discrete, gamma=0.9)
    sources = []
    for i, size in enumerate(sizes):
        latents = torch.randn(size, Z, generator=torch.Generator().manual_seed(i))
        tasks = env_class.family.sample_uniform(size, seed=i)
        env = TransformedEnv(env_class(tasks, seed=i), LatentContext(latents))
        with torch.no_grad():
            data = env.rollout(1, actor, break_when_any_done=False)[:, 0]
        data.set(f"only_in_source_{i}", torch.zeros(size))  # sources need not share extras
        sources.append(data)
    return objective.loss, sources


def _per_transition(loss, batch, seed):
    """Each transition's unreduced loss terms: the reference, from TorchRL's reduction="none"."""
    reduction, mode = loss.reduction, loss.scalar_output_mode
    loss.reduction, loss.scalar_output_mode = "none", "exclude"
    try:
        torch.manual_seed(seed)
        return loss(batch.exclude(loss.tensor_keys.priority_weight))
    finally:
        loss.reduction, loss.scalar_output_mode = reduction, mode


@pytest.mark.parametrize(
    ("env_class", "discrete"),
    [
        pytest.param(Navigation2DEnv, False, id="navigation2d"),
        pytest.param(CartPoleEnv, True, id="cartpole"),
    ],
)
@pytest.mark.parametrize(("sizes", "weights"), [((6, 6), (1.0, 1.0)), ((4, 8), (2.0, 0.5))])
def test_one_call_is_the_weighted_sum_of_the_sources_means(env_class, discrete, sizes, weights):
    loss, sources = _objective_and_sources(env_class, discrete, sizes)
    batch, factor = weighted_sources(loss, list(zip(sources, weights, strict=True)))
    assert batch.shape == (sum(sizes),)
    assert factor == pytest.approx(sum(weights))
    torch.manual_seed(7)
    mixed = loss(batch.clone())
    each = _per_transition(loss, batch, seed=7)  # the same rows and draws, unreduced
    first = slice(0, sizes[0])
    second = slice(sizes[0], None)
    for term in TERMS:
        expected = weights[0] * each[term][first].mean() + weights[1] * each[term][second].mean()
        torch.testing.assert_close(factor * mixed[term], expected, msg=term)


def test_one_source_is_its_own_mean():
    loss, (source,) = _objective_and_sources(Navigation2DEnv, False, (5,))
    batch, factor = weighted_sources(loss, [(source, 3.0)])
    torch.manual_seed(1)
    mixed = loss(batch.clone())
    torch.manual_seed(1)
    plain = loss(source.clone())
    for term in TERMS:
        torch.testing.assert_close(factor * mixed[term], 3.0 * plain[term], msg=term)


def test_only_the_keys_the_loss_reads_travel():
    loss, sources = _objective_and_sources(Navigation2DEnv, False, (2, 3))
    batch, _ = weighted_sources(loss, [(sources[0], 1.0), (sources[1], 1.0)])
    assert "only_in_source_0" not in batch.keys()  # noqa: SIM118 (a TensorDict's own keys)
    assert keys.TASK_ID not in batch.keys()  # noqa: SIM118
    assert all(batch.get(key, None) is not None for key in loss.in_keys)


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda s: [], "at least one"),
        (lambda s: [(s[0], -1.0)], "weight -1.0"),
        (lambda s: [(s[0], float("nan"))], "weight nan"),
        (lambda s: [(s[0], float("inf"))], "weight inf"),
        (lambda s: [(s[0], 0.0), (s[1], 0.0)], "every source weight is 0"),
        (lambda s: [(s[0][:0], 1.0)], "source 0 must be a non-empty batch"),
        (lambda s: [(s[0], 1.0), (s[1][None], 1.0)], r"source 1 must be a non-empty batch \[n\]"),
    ],
)
def test_bad_sources_are_named(make, match):
    loss, sources = _objective_and_sources(Navigation2DEnv, False, (2, 2))
    with pytest.raises(ValueError, match=match):
        weighted_sources(loss, make(sources))
