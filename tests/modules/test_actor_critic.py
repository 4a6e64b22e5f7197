"""z-conditioned SAC agent: TorchRL losses run, actions in spec, and no gradient reaches z."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn
from torchrl.envs import TransformedEnv
from torchrl.objectives import DiscreteSACLoss, SACLoss

from metadreamer_rl import keys
from metadreamer_rl.collectors import LatentContext
from metadreamer_rl.families import CartPoleEnv, MetaEnv, Navigation2DEnv, PointRobotEnv
from metadreamer_rl.imagination import ImaginedMetaEnv
from metadreamer_rl.modules import make_decoder
from metadreamer_rl.modules.actor_critic import (
    POLICY_LATENT,
    make_discrete_sac_agent,
    make_sac_agent,
    make_sac_loss,
    make_value_network,
)

torch.set_num_threads(1)

Z, B, T = 3, 4, 5
FAMILIES = [
    pytest.param(Navigation2DEnv, False, id="navigation2d"),
    pytest.param(CartPoleEnv, True, id="cartpole"),
]


def _agent(env_class: type[MetaEnv], discrete: bool, **kwargs):
    torch.manual_seed(0)
    factory = make_discrete_sac_agent if discrete else make_sac_agent
    return factory(env_class, latent_dim=Z, hidden_dim=16, **kwargs)


def _real_env(env_class: type[MetaEnv], latents: torch.Tensor) -> TransformedEnv:
    tasks = env_class.family.sample_uniform(len(latents), seed=0)
    return TransformedEnv(env_class(tasks, seed=0), LatentContext(latents))


def _batch(env_class, discrete):
    """A real rollout [B, T] with the latent, collected with the agent's own actor."""
    actor, qvalue = _agent(env_class, discrete)
    latents = torch.randn(B, Z, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        data = _real_env(env_class, latents).rollout(T, actor, break_when_any_done=False)
    return actor, qvalue, data


@pytest.mark.parametrize(("env_class", "discrete"), FAMILIES)
def test_sac_loss_is_finite_on_real_transitions(env_class, discrete):
    actor, qvalue, data = _batch(env_class, discrete)
    assert data.shape == (B, T)
    objective = make_sac_loss(actor, qvalue, discrete=discrete, gamma=0.9)
    assert isinstance(objective.loss, DiscreteSACLoss if discrete else SACLoss)
    assert objective.loss.value_estimator.gamma == pytest.approx(0.9)
    out = objective.loss(data)
    for name in ("loss_actor", "loss_qvalue", "loss_alpha"):
        assert out[name].shape == ()
        assert torch.isfinite(out[name]), name
    (out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]).backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in actor.parameters())
    # the loss trains its own ensemble of critics, built from qvalue
    critics = objective.loss.qvalue_network_params.values(True, True)
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in critics)
    torch.optim.SGD(objective.loss.parameters(), lr=0.1).step()
    before = objective.loss.target_qvalue_network_params.clone()
    objective.target_updater.step()  # the targets follow the updated critics
    after = objective.loss.target_qvalue_network_params
    assert ((after - before).abs() > 0).any()


def _encoder_latents(data, encoder: nn.Module) -> None:
    """Replaces the latents by an encoder's output (with a graph) at t and t+1."""
    source = torch.randn(*data.shape, 2, generator=torch.Generator().manual_seed(2))
    data.set(keys.LATENT_SAMPLE, encoder(source))
    data.set((keys.NEXT, *keys.LATENT_SAMPLE), encoder(source + 1))


@pytest.mark.parametrize(("env_class", "discrete"), FAMILIES)
@pytest.mark.parametrize("detach", [True, False], ids=["detached", "not-detached"])
def test_no_policy_gradient_reaches_the_encoder(env_class, discrete, detach):
    _, _, data = _batch(env_class, discrete)
    actor, qvalue = _agent(env_class, discrete, detach_latent=detach)
    encoder = nn.Linear(2, Z)
    _encoder_latents(data, encoder)  # not detached by hand: requires grad
    assert data.get(keys.LATENT_SAMPLE).requires_grad
    loss = make_sac_loss(actor, qvalue, discrete=discrete).loss
    out = loss(data)
    (out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]).backward()
    if detach:  # the factory's detach blocks every policy loss
        assert encoder.weight.grad is None
        assert encoder.bias.grad is None
    else:  # the check has teeth: without the detach the gradient does reach the encoder
        assert encoder.weight.grad is not None
        assert encoder.weight.grad.abs().sum() > 0


@pytest.mark.parametrize(("env_class", "discrete"), FAMILIES)
def test_networks_read_observation_and_latent_only(env_class, discrete):
    actor, qvalue = _agent(env_class, discrete)
    assert set(actor.in_keys) == {keys.OBSERVATION, keys.LATENT_SAMPLE}
    expected = {keys.OBSERVATION, keys.LATENT_SAMPLE} | (set() if discrete else {keys.ACTION})
    assert set(qvalue.in_keys) == expected
    # the first module of each network is the latent's detach
    assert actor.module[0].module[0].out_keys == [POLICY_LATENT]
    assert qvalue[0].out_keys == [POLICY_LATENT]


@pytest.mark.parametrize(("env_class", "discrete"), FAMILIES)
def test_actor_acts_in_spec_on_real_and_imagined_envs(env_class, discrete):
    actor, _ = _agent(env_class, discrete)
    latents = torch.randn(B, Z, generator=torch.Generator().manual_seed(3))
    real = _real_env(env_class, latents)
    torch.manual_seed(0)
    decoder = make_decoder(env_class, latent_dim=Z, physics=False, hidden_dim=8)
    starts = torch.zeros(B, env_class.state_dim)
    imagined = ImaginedMetaEnv(env_class, decoder, latents, starts, horizon=T, seed=0)
    for env in (real, imagined):
        with torch.no_grad():
            data = env.rollout(T, policy=actor, break_when_any_done=False)
        assert data.shape == (B, T)
        action = data[keys.ACTION]
        for t in range(T):
            assert env.action_spec.is_in(action[:, t])
        torch.testing.assert_close(data[keys.LATENT_SAMPLE], latents.unsqueeze(1).expand(B, T, Z))


def test_factories_check_the_action_space():
    with pytest.raises(TypeError, match="discrete"):
        make_sac_agent(CartPoleEnv, latent_dim=Z)
    with pytest.raises(TypeError, match="one-hot or categorical"):
        make_discrete_sac_agent(Navigation2DEnv, latent_dim=Z)


def test_categorical_index_actions():
    actor, qvalue = _agent(CartPoleEnv, True, env_kwargs={"categorical_action_encoding": True})
    latents = torch.zeros(B, Z)
    tasks = CartPoleEnv.family.sample_uniform(B, seed=0)
    env = TransformedEnv(
        CartPoleEnv(tasks, seed=0, categorical_action_encoding=True), LatentContext(latents)
    )
    with torch.no_grad():
        data = env.rollout(T, actor, break_when_any_done=False)
    assert data[keys.ACTION].shape == (B, T)
    out = make_sac_loss(actor, qvalue, discrete=True).loss(data)
    assert torch.isfinite(out["loss_qvalue"])


@pytest.mark.parametrize(("env_class", "discrete"), FAMILIES)
def test_critic_latent_grad_lets_only_the_critic_reach_the_encoder(env_class, discrete):
    _, _, data = _batch(env_class, discrete)
    actor, qvalue = _agent(env_class, discrete, critic_latent_grad=True)
    encoder = nn.Linear(2, Z)
    _encoder_latents(data, encoder)
    with torch.no_grad():
        actor_out = actor(data.clone())
    assert not actor_out.get(POLICY_LATENT).requires_grad  # the actor still reads z detached
    value = qvalue(data.clone()).get("action_value" if discrete else "state_action_value")
    value.sum().backward()
    assert encoder.weight.grad is not None
    assert encoder.weight.grad.abs().sum() > 0


def test_value_network_reads_observation_and_detached_latent():
    value = make_value_network(Navigation2DEnv, latent_dim=Z, hidden_dim=8, num_layers=3)
    assert set(value.in_keys) == {keys.OBSERVATION, keys.LATENT_SAMPLE}
    encoder = nn.Linear(2, Z)
    _, _, data = _batch(Navigation2DEnv, False)
    _encoder_latents(data, encoder)
    out = value(data.clone()).get("state_value")
    assert out.shape == (B, T, 1)
    assert sum(isinstance(m, nn.Linear) for m in value.modules()) == 4
    out.sum().backward()
    assert encoder.weight.grad is None  # z enters detached
    with pytest.raises(ValueError, match="latent_dim"):
        make_value_network(Navigation2DEnv, latent_dim=0)


def test_discrete_actor_acts_one_hot_where_its_logits_tie():
    """TorchRL's OneHotCategorical mode marks every tied maximum; the actor's must not."""
    from metadreamer_rl.modules.actor_critic import OneHotArgmax

    tied = OneHotArgmax(logits=torch.tensor([[0.3, 0.3], [0.1, 0.5]]))
    assert torch.equal(tied.mode, torch.tensor([[1, 0], [0, 1]]))
    assert torch.equal(tied.deterministic_sample, tied.mode)


@pytest.mark.parametrize(
    ("env_class", "half_width"), [(Navigation2DEnv, 1.0), (PointRobotEnv, 0.1)]
)
def test_the_target_entropy_is_minus_dim_moved_to_the_action_box(env_class, half_width):
    """A fresh, broad policy lies above the target in every box, so the temperature falls.

    With SAC's unit-box target of -2 the point robot's [-0.1, 0.1]^2 (at most 2 log 0.2 = -3.2
    nats) never reaches it and the temperature can only grow.
    """
    actor, qvalue, data = _batch(env_class, discrete=False)
    loss = make_sac_loss(actor, qvalue, discrete=False).loss
    expected = -2 + 2 * math.log(half_width)
    assert loss.target_entropy.item() == pytest.approx(expected)
    out = loss(data)
    assert out["entropy"] > expected  # a fresh policy explores more than the target asks
    out["loss_alpha"].backward()
    assert loss.log_alpha.grad > 0  # gradient descent lowers the temperature
