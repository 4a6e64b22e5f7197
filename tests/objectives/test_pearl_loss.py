"""PEARL's objective: the product of Gaussians and which losses reach the encoder."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import LossModule

from metadreamer_rl import keys
from metadreamer_rl.families import CartPoleEnv, Navigation2DEnv
from metadreamer_rl.modules.actor_critic import (
    make_discrete_sac_agent,
    make_sac_agent,
    make_sac_loss,
    make_value_network,
)
from metadreamer_rl.modules.encoders import ProductOfGaussiansEncoder, gaussian_product
from metadreamer_rl.objectives.pearl import PEARLLoss, task_posterior

Z = 3


def closed_form_product(mu: torch.Tensor, var: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Multiplies the Gaussians one at a time with the two-factor formula."""
    mean, variance = mu[0], var[0]
    for m, v in zip(mu[1:], var[1:], strict=True):
        mean, variance = (mean * v + m * variance) / (variance + v), variance * v / (variance + v)
    return mean, variance


class TestProductOfGaussians:
    def test_running_product_matches_the_two_factor_formula(self):
        generator = torch.Generator().manual_seed(0)
        mu = torch.randn(6, Z, generator=generator, dtype=torch.float64)
        var = torch.rand(6, Z, generator=generator, dtype=torch.float64) + 0.1
        loc, scale = gaussian_product(mu.unsqueeze(0), var.unsqueeze(0))
        for t in range(1, 7):
            mean, variance = closed_form_product(mu[:t], var[:t])
            torch.testing.assert_close(loc[0, t - 1], mean)
            torch.testing.assert_close(scale[0, t - 1], variance.sqrt())

    def test_product_of_equal_factors_shrinks_the_variance_by_their_number(self):
        mu = torch.full((1, 4, 1), 0.7, dtype=torch.float64)
        loc, scale = gaussian_product(mu, torch.full_like(mu, 2.0))
        torch.testing.assert_close(loc[0, :, 0], torch.full((4,), 0.7, dtype=torch.float64))
        expected = torch.tensor([2.0 / n for n in range(1, 5)], dtype=torch.float64).sqrt()
        torch.testing.assert_close(scale[0, :, 0], expected)

    def test_task_posterior_is_the_product_over_the_whole_context(self):
        torch.manual_seed(0)
        encoder = ProductOfGaussiansEncoder(2, 2, Z, hidden_dim=8, num_layers=3)
        context = _context(num_tasks=2, length=5)
        loc, scale = task_posterior(encoder, context)
        tuples = encoder.context_tuples(*(context.get(k) for k in _CONTEXT_KEYS))
        raw_mu, raw_var = encoder.net(tuples).chunk(2, dim=-1)
        var = torch.nn.functional.softplus(raw_var) + 1e-6
        for task in range(2):
            mean, variance = closed_form_product(raw_mu[task].double(), var[task].double())
            torch.testing.assert_close(loc[task].double(), mean, rtol=1e-4, atol=1e-5)
            torch.testing.assert_close(scale[task].double(), variance.sqrt(), rtol=1e-4, atol=1e-5)

    def test_task_posterior_names_missing_keys_and_bad_shapes(self):
        encoder = ProductOfGaussiansEncoder(2, 2, Z)
        context = _context(num_tasks=2, length=5)
        with pytest.raises(KeyError, match="reward"):
            task_posterior(encoder, context.exclude((keys.NEXT, keys.REWARD)))
        with pytest.raises(ValueError, match=r"\[tasks, transitions\]"):
            task_posterior(encoder, context.reshape(-1))

    def test_encoder_layers_are_configurable(self):
        encoder = ProductOfGaussiansEncoder(2, 2, Z, hidden_dim=8, num_layers=3)
        assert sum(isinstance(m, torch.nn.Linear) for m in encoder.net.modules()) == 4
        with pytest.raises(ValueError, match="num_layers"):
            ProductOfGaussiansEncoder(2, 2, Z, num_layers=0)


_CONTEXT_KEYS = (
    keys.OBSERVATION,
    keys.ACTION,
    (keys.NEXT, keys.REWARD),
    (keys.NEXT, keys.OBSERVATION),
)


def _context(num_tasks: int, length: int, *, discrete: bool = False) -> TensorDict:
    S, A = (4, 2) if discrete else (2, 2)
    shape = (num_tasks, length)
    if discrete:
        action = torch.nn.functional.one_hot(torch.randint(2, shape), 2)
    else:
        action = torch.rand(*shape, A) * 2 - 1
    return TensorDict(
        {
            keys.OBSERVATION: torch.randn(*shape, S),
            keys.ACTION: action,
            keys.NEXT: {
                keys.OBSERVATION: torch.randn(*shape, S),
                keys.REWARD: torch.randn(*shape, 1),
                keys.DONE: torch.zeros(*shape, 1, dtype=torch.bool),
                keys.TERMINATED: torch.zeros(*shape, 1, dtype=torch.bool),
            },
        },
        batch_size=shape,
    )


def _pearl_loss(discrete: bool) -> PEARLLoss:
    torch.manual_seed(0)
    env_class = CartPoleEnv if discrete else Navigation2DEnv
    S, A = (4, 2) if discrete else (2, 2)
    nets = {"latent_dim": Z, "hidden_dim": 16, "num_layers": 2}
    if discrete:
        actor, qvalue = make_discrete_sac_agent(env_class, critic_latent_grad=True, **nets)
        objective = make_sac_loss(actor, qvalue, discrete=True, alpha_init=1.0, fixed_alpha=True)
    else:
        actor, qvalue = make_sac_agent(env_class, critic_latent_grad=True, **nets)
        objective = make_sac_loss(
            actor,
            qvalue,
            discrete=False,
            alpha_init=1.0,
            fixed_alpha=True,
            value_network=make_value_network(env_class, **nets),
        )
    encoder = ProductOfGaussiansEncoder(S, A, Z, hidden_dim=16)
    return PEARLLoss(encoder, objective.loss, kl_lambda=0.1, reward_scale=5.0)


def _grad_norms(module: torch.nn.Module, loss: torch.Tensor) -> float:
    module.zero_grad()
    loss.backward(retain_graph=True)
    return sum(float(p.grad.abs().sum()) for p in module.parameters() if p.grad is not None)


@pytest.mark.parametrize("discrete", [False, True], ids=["continuous", "discrete"])
class TestGradientRouting:
    def test_encoder_learns_from_the_critic_and_the_kl_only(self, discrete):
        loss = _pearl_loss(discrete)
        terms = loss(
            loss.meta_batch(_context(4, 8, discrete=discrete), _context(4, 6, discrete=discrete))
        )
        encoder = loss.encoder
        assert _grad_norms(encoder, terms["loss_qvalue"]) > 0
        assert _grad_norms(encoder, terms["loss_kl"]) > 0
        assert _grad_norms(encoder, terms["loss_actor"]) == 0
        if not discrete:
            assert _grad_norms(encoder, terms["loss_value"]) == 0
            assert _grad_norms(encoder, terms["loss_policy_reg"]) == 0

    def test_actor_loss_trains_the_actor_and_not_the_critic(self, discrete):
        loss = _pearl_loss(discrete)
        terms = loss(
            loss.meta_batch(_context(4, 8, discrete=discrete), _context(4, 6, discrete=discrete))
        )
        sac = loss.sac_loss
        actor_params = list(sac.actor_network_params.values(True, True))
        critic_params = list(sac.qvalue_network_params.values(True, True))
        loss.zero_grad()
        terms["loss_actor"].backward()
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in actor_params)
        assert all(p.grad is None or p.grad.abs().sum() == 0 for p in critic_params)


class TestLossTerms:
    def test_kl_is_summed_over_tasks_and_weighted(self):
        loss = _pearl_loss(False)
        context = _context(4, 8)
        terms = loss(loss.meta_batch(context, _context(4, 6)))
        loc, scale = task_posterior(loss.encoder, context)
        kl = (0.5 * (loc.square() + scale.square() - 1) - scale.log()).sum()
        torch.testing.assert_close(terms["kl"], kl.detach())
        torch.testing.assert_close(terms["loss_kl"], 0.1 * kl.detach())

    def test_sac_batch_scales_rewards_and_detaches_the_target_latent(self):
        loss = _pearl_loss(False)
        batch = _context(2, 3)
        latent = torch.randn(2, Z, requires_grad=True)
        flat = loss.sac_batch(batch, latent)
        assert flat.shape == (6,)
        torch.testing.assert_close(
            flat.get((keys.NEXT, keys.REWARD)),
            5.0 * batch.get((keys.NEXT, keys.REWARD)).reshape(6, 1),
        )
        assert flat.get(keys.LATENT_SAMPLE).requires_grad
        assert not flat.get((keys.NEXT, *keys.LATENT_SAMPLE)).requires_grad
        torch.testing.assert_close(flat.get(keys.LATENT_SAMPLE)[3], latent[1])
        # The caller's batch is not modified.
        assert keys.LATENT not in batch

    def test_policy_regulariser_is_on_the_actors_pre_squash_loc_and_log_scale(self):
        loss = _pearl_loss(False)
        loss.policy_mean_reg, loss.policy_std_reg = 0.3, 0.7
        context, batch = _context(4, 8), _context(4, 6)
        torch.manual_seed(5)
        terms = loss(loss.meta_batch(context, batch))
        # The same z, redrawn from the same seed; the actor's first module gives loc and scale.
        torch.manual_seed(5)
        loc, scale = task_posterior(loss.encoder, context)
        latent = loc + scale * torch.randn_like(loc)
        policy_input = batch.reshape(-1).select(keys.OBSERVATION)
        policy_input.set(keys.LATENT_SAMPLE, latent.repeat_interleave(6, dim=0))
        params = loss.sac_loss.actor_network[0](policy_input)
        expected = 0.3 * params["loc"].square().mean() + 0.7 * params["scale"].log().square().mean()
        torch.testing.assert_close(terms["loss_policy_reg"], expected)
        actor = loss.sac_loss.actor_network
        assert _grad_norms(actor, terms["loss_policy_reg"]) > 0

    def test_bad_arguments_are_named(self):
        loss = _pearl_loss(False)
        with pytest.raises(ValueError, match="same N tasks"):
            loss(loss.meta_batch(_context(3, 8), _context(4, 6)))
        with pytest.raises(TypeError, match="ProductOfGaussiansEncoder"):
            PEARLLoss(torch.nn.Linear(2, 2), loss.sac_loss)
        with pytest.raises(ValueError, match="kl_lambda"):
            PEARLLoss(loss.encoder, loss.sac_loss, kl_lambda=-1.0)
        actor, qvalue = make_sac_agent(Navigation2DEnv, latent_dim=Z, hidden_dim=8)
        plain = make_sac_loss(actor, qvalue, discrete=False).loss
        with pytest.raises(ValueError, match="value_network"):
            PEARLLoss(loss.encoder, plain)

    def test_missing_inputs_are_named(self):
        loss = _pearl_loss(False)
        meta_batch = loss.meta_batch(_context(4, 8), _context(4, 6))
        with pytest.raises(KeyError, match="rl_batch"):
            loss(meta_batch.exclude("rl_batch"))

    def test_losses_are_finite(self):
        loss = _pearl_loss(False)
        terms = loss(loss.meta_batch(_context(4, 8), _context(4, 6)))
        assert all(math.isfinite(float(v.detach())) for v in terms.values())


class TestLossModule:
    def test_is_a_torchrl_loss_module_with_accepted_keys(self):
        loss = _pearl_loss(False)
        assert isinstance(loss, LossModule)
        assert loss.tensor_keys.context == "context"
        assert loss.tensor_keys.rl_batch == "rl_batch"
        assert loss.tensor_keys.latent == keys.LATENT_SAMPLE
        with pytest.raises(ValueError, match="not an accepted tensordict key"):
            loss.set_keys(observation="obs")

    def test_set_keys_moves_the_inputs_and_where_z_is_written(self):
        loss = _pearl_loss(False)
        context, batch = _context(4, 8), _context(4, 6)
        torch.manual_seed(3)
        default = loss(loss.meta_batch(context, batch))
        loss.set_keys(context=("meta", "context"), rl_batch=("meta", "rl"))
        meta_batch = loss.meta_batch(context, batch)
        assert ("meta", "rl") in meta_batch.keys(include_nested=True)
        torch.manual_seed(3)
        moved = loss(meta_batch)
        for name in ("loss_qvalue", "loss_kl", "loss_actor", "loss_value"):
            torch.testing.assert_close(moved[name], default[name])
        loss.set_keys(latent="z")
        assert "z" in loss.sac_batch(batch, torch.zeros(4, Z))
