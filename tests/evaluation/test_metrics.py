"""The appendix metrics on oracle encoder-decoders whose true scores are known, and on bad input."""

from __future__ import annotations

import json
import math

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from metadreamer_rl import keys
from metadreamer_rl.algorithms import EncoderDecoderConfig, EncoderDecoderTrainer
from metadreamer_rl.data import TaskReplay, collect_transitions
from metadreamer_rl.evaluation import (
    MetricResult,
    disentanglement_score,
    evaluate_encoder_decoder,
    intra_cluster_variance,
    posterior_mean,
    reconstruction_error,
    sci_error,
    sfi_error,
)
from metadreamer_rl.families import CartPoleEnv, MetaEnv, Navigation2DEnv
from metadreamer_rl.families.cartpole import CartPolePhysics, shaped_reward
from metadreamer_rl.families.navigation2d import Navigation2DPhysics
from metadreamer_rl.families.navigation2d.physics import goal_reward
from metadreamer_rl.imagination import interpolate_latents
from metadreamer_rl.modules import ContextDecoder, make_context_encoder
from metadreamer_rl.modules.decoders import PhysicsInformedTransition
from metadreamer_rl.modules.encoders import ContextEncoder

LATENT_DIM = 3
C = 1 / math.sqrt(2)
# Factor (normalised to [-1, 1]) -> latent maps: the last latent dimension is inactive.
DISENTANGLED = torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]])
ENTANGLED = torch.tensor([[C, C], [C, -C], [0.0, 0.0]])  # both goal axes, rotated 45 degrees


class OracleEncoder(ContextEncoder):
    """``z = mixing @ normalise(speculate_factors(window))``: a fixed linear map of the truth.

    It sees only (s, a, r, s') tuples, like any encoder; the family's speculator recovers the
    factors exactly from noise-free transitions. Every step reports the whole window's posterior.
    """

    def __init__(self, env_class: type[MetaEnv], mixing: torch.Tensor) -> None:
        super().__init__(env_class.state_dim, env_class.action_dim, mixing.shape[0])
        self.env_class = env_class
        family = env_class.family
        self.register_buffer("mixing", mixing)
        self.register_buffer("low", family.low())
        self.register_buffer("width", family.high() - family.low())

    def _encode(self, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        S, A = self.observation_dim, self.action_dim
        transitions = TensorDict(
            {
                keys.OBSERVATION: context[..., :S],
                keys.ACTION: context[..., S : S + A],
                (keys.NEXT, keys.REWARD): context[..., S + A : S + A + 1],
                # the encoders read s' as the change s' - s
                (keys.NEXT, keys.OBSERVATION): context[..., :S] + context[..., S + A + 1 :],
            },
            batch_size=context.shape[:2],
        )
        factors = self.env_class.speculate_factors(transitions)  # [B, K]
        z = (2 * (factors - self.low) / self.width - 1) @ self.mixing.T
        loc = z.unsqueeze(1).expand(-1, context.shape[1], -1)
        # Confident on the dimensions that carry a factor, the prior's N(0, 1) on the others.
        scale = torch.where(self.mixing.abs().sum(-1) > 0, 0.01, 1.0).to(loc)
        return loc, scale.expand_as(loc)

    def factors_of(self, latent: torch.Tensor) -> torch.Tensor:
        """Inverse map: factors ``[..., K]`` of latents ``[..., Z]``."""
        normalised = latent @ torch.linalg.pinv(self.mixing).T
        return self.low + (normalised + 1) / 2 * self.width


class OracleNavigationReward(nn.Module):
    def __init__(self, oracle: OracleEncoder) -> None:
        super().__init__()
        self.oracle = oracle

    def forward(self, observation, action, next_observation, latent):
        return goal_reward(next_observation, self.oracle.factors_of(latent))


class OracleCartPoleTransition(nn.Module):
    def __init__(self, oracle: OracleEncoder) -> None:
        super().__init__()
        self.oracle = oracle

    def forward(self, observation, action, latent):
        return CartPolePhysics()(observation, action, self.oracle.factors_of(latent))


class OracleCartPoleReward(nn.Module):
    def forward(self, observation, action, next_observation, latent):
        return shaped_reward(next_observation)


def oracle_decoder(oracle: OracleEncoder) -> ContextDecoder:
    """The true physics and reward of the oracle's family, with factors read from z."""
    if oracle.env_class is Navigation2DEnv:
        transition = PhysicsInformedTransition(Navigation2DPhysics(), LATENT_DIM)
        return ContextDecoder(transition, OracleNavigationReward(oracle))
    return ContextDecoder(OracleCartPoleTransition(oracle), OracleCartPoleReward())


def real_context(env_class: type[MetaEnv], N: int = 6, M: int = 3, L: int = 16, seed: int = 0):
    """Windows ``[N, M, L]`` of N uniform tasks and their factors ``[N, K]``."""
    tasks = env_class.family.sample_uniform(N, seed=seed)
    data = collect_transitions(tasks, rollouts_per_task=M, steps=L, seed=seed)
    return data.reshape(N, M, L), tasks.factors


FAMILIES = [
    pytest.param(Navigation2DEnv, id="navigation2d"),
    pytest.param(CartPoleEnv, id="cartpole"),
]
DEVICES = [
    pytest.param("cpu", id="cpu"),
    pytest.param(
        "cuda",
        id="cuda",
        marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device"),
    ),
]


def _oracle(env_class, mixing=DISENTANGLED):
    encoder = OracleEncoder(env_class, mixing)
    return encoder, oracle_decoder(encoder)


def _score(env_class, encoder, **kwargs):
    defaults = {
        "num_train_batches": 40,
        "num_test_batches": 100,
        "pairs_per_batch": 8,
        "context_length": 12,
        "seed": 0,
    }
    return disentanglement_score(env_class, encoder, **(defaults | kwargs))


# ---- 1. disentanglement score --------------------------------------------------------------------
@pytest.mark.parametrize("env_class", FAMILIES)
@pytest.mark.parametrize("device", DEVICES)
def test_disentangled_oracle_scores_one(env_class, device):
    encoder = OracleEncoder(env_class, DISENTANGLED).to(device)
    assert _score(env_class, encoder, device=device) >= 0.97


def test_entangled_oracle_scores_near_chance():
    # Rotated by 45 degrees, a change of either goal coordinate moves both latents equally.
    assert _score(Navigation2DEnv, OracleEncoder(Navigation2DEnv, ENTANGLED)) < 0.7


def test_random_encoder_scores_near_chance():
    torch.manual_seed(0)
    encoder = make_context_encoder("gru", observation_dim=2, action_dim=2, latent_dim=3)
    assert _score(Navigation2DEnv, encoder) < 0.8


def test_disentanglement_is_deterministic_given_seed():
    torch.manual_seed(1)
    encoder = make_context_encoder("mlp", observation_dim=2, action_dim=2, latent_dim=3)
    a = _score(Navigation2DEnv, encoder, num_test_batches=30, seed=3)
    torch.manual_seed(123)  # the global RNG does not matter
    assert _score(Navigation2DEnv, encoder, num_test_batches=30, seed=3) == a
    assert 0.0 <= a <= 1.0


def test_disentanglement_rejects_empty_batches():
    with pytest.raises(ValueError, match="must be positive"):
        _score(Navigation2DEnv, OracleEncoder(Navigation2DEnv, DISENTANGLED), pairs_per_batch=0)


# ---- 2. intra-cluster variance -------------------------------------------------------------------
def test_intra_cluster_variance_of_known_latents():
    latents = torch.zeros(2, 2, 3)
    latents[0, 1, 0] = 2.0  # task 0: both windows 1 from their mean; task 1: identical windows
    result = intra_cluster_variance(latents)
    assert result.mean == pytest.approx(0.5, abs=1e-5)


def test_intra_cluster_variance_from_context():
    context, _ = real_context(Navigation2DEnv)
    encoder = OracleEncoder(Navigation2DEnv, DISENTANGLED)
    from_context = intra_cluster_variance(context, encoder).mean
    assert from_context == pytest.approx(
        intra_cluster_variance(posterior_mean(encoder, context)).mean
    )
    assert from_context < 1e-4  # every window of a task gives the same latent
    with pytest.raises(ValueError, match="needs the encoder"):
        intra_cluster_variance(context)
    with pytest.raises(ValueError, match=r"\[N, M, Z\]"):
        intra_cluster_variance(torch.zeros(4, 3))


# ---- 3-5. reconstruction, SFI and SCI of the true physics ----------------------------------------
@pytest.mark.parametrize("env_class", FAMILIES)
@pytest.mark.parametrize("device", DEVICES)
def test_true_physics_has_zero_errors(env_class, device):
    encoder, decoder = _oracle(env_class)
    encoder, decoder = encoder.to(device), decoder.to(device)
    context, factors = real_context(env_class)
    context = context.to(device)

    reconstruction = reconstruction_error(encoder, decoder, context)
    assert reconstruction.mean < 1e-8
    assert set(reconstruction.parts) == {"transition", "reward"}

    sfi = sfi_error(env_class, encoder, decoder, context, factors, imagination_steps=12)
    assert sfi.mean < 1e-3
    assert sfi.var < 1e-6
    assert set(sfi.per_factor) == set(env_class.family.factor_names)

    means = posterior_mean(encoder, context).mean(1)
    active = torch.tensor([True, True, False])
    latents = interpolate_latents(
        means, active, density=2, generator=torch.Generator().manual_seed(0)
    ).latents
    pool = context[keys.OBSERVATION].reshape(1, -1, env_class.state_dim)
    sci = sci_error(
        env_class,
        encoder,
        decoder,
        latents,
        pool.expand(len(latents), -1, -1),
        imagination_steps=12,
        active=active,
    )
    assert sci.mean < 1e-4
    assert sci.var < 1e-8


class _ShiftedGoal(nn.Module):
    """The true Navigation-2D reward of a goal moved by ``shift``."""

    def __init__(self, oracle: OracleEncoder, shift: torch.Tensor) -> None:
        super().__init__()
        self.oracle, self.shift = oracle, shift

    def forward(self, observation, action, next_observation, latent):
        return goal_reward(next_observation, self.oracle.factors_of(latent) + self.shift)


def test_errors_of_a_biased_decoder():
    encoder, decoder = _oracle(Navigation2DEnv)
    decoder.reward = _ShiftedGoal(encoder, torch.tensor([0.5, 0.0]))
    context, factors = real_context(Navigation2DEnv)

    sfi = sfi_error(Navigation2DEnv, encoder, decoder, context, factors, imagination_steps=12)
    assert sfi.per_factor["x_goal"] == pytest.approx(0.5, abs=1e-3)
    assert sfi.per_factor["y_goal"] == pytest.approx(0.0, abs=1e-3)
    assert sfi.mean == pytest.approx(0.25, abs=1e-3)
    assert sfi.var == pytest.approx(0.0625, abs=1e-3)  # half the errors 0.5, half 0

    # Re-encoding sees goals 0.5 m off in x: 0.25 in normalised units on latent 0, none on 1.
    latents = torch.tensor([[0.0, 0.0, 0.0], [-0.5, 0.5, 0.0]])
    starts = torch.zeros(2, 2)
    active = torch.tensor([True, True, False])
    sci = sci_error(Navigation2DEnv, encoder, decoder, latents, starts, imagination_steps=12)
    assert sci.mean == pytest.approx(0.25 / 3, abs=1e-4)
    sci = sci_error(
        Navigation2DEnv, encoder, decoder, latents, starts, imagination_steps=12, active=active
    )
    assert sci.mean == pytest.approx(0.125, abs=1e-4)

    decoder = oracle_decoder(encoder)
    plus_one = decoder.reward

    class PlusOne(nn.Module):
        def forward(self, *args):
            return plus_one(*args) + 1.0

    decoder.reward = PlusOne()
    reconstruction = reconstruction_error(encoder, decoder, context)
    assert reconstruction.parts["reward"] == pytest.approx(1.0, abs=1e-5)
    assert reconstruction.parts["transition"] == pytest.approx(0.0, abs=1e-8)
    assert reconstruction.mean == pytest.approx(1.0, abs=1e-5)


def test_reconstruction_uses_the_posterior_mean():
    """An encoder with a huge posterior scale still reconstructs exactly: z is its mean."""
    encoder, decoder = _oracle(Navigation2DEnv)
    encoder._encode = lambda context: (
        OracleEncoder._encode(encoder, context)[0],
        torch.full((*context.shape[:2], LATENT_DIM), 10.0),
    )
    context, _ = real_context(Navigation2DEnv)
    assert reconstruction_error(encoder, decoder, context.exclude(keys.TASK_ID)).mean < 1e-8


def test_sci_variance_over_repeated_imaginations():
    encoder = make_context_encoder("gru", observation_dim=2, action_dim=2, latent_dim=LATENT_DIM)
    _, decoder = _oracle(Navigation2DEnv)
    latents, starts = torch.zeros(3, LATENT_DIM), torch.zeros(3, 2)
    many = sci_error(Navigation2DEnv, encoder, decoder, latents, starts, imagination_steps=8)
    assert many.var > 0  # the random policy makes every imagination different
    one = sci_error(
        Navigation2DEnv,
        encoder,
        decoder,
        latents,
        starts,
        imagination_steps=8,
        rollouts_per_latent=1,
    )
    assert one.var is None


def test_bad_inputs_raise_clear_errors():
    encoder, decoder = _oracle(Navigation2DEnv)
    context, factors = real_context(Navigation2DEnv, N=2, M=2, L=6)
    with pytest.raises(ValueError, match=r"true_factors must be \[2, 2\]"):
        sfi_error(Navigation2DEnv, encoder, decoder, context, factors[:1])
    with pytest.raises(ValueError, match=r"windows \[N, M, L\]"):
        sfi_error(Navigation2DEnv, encoder, decoder, context[0], factors)
    with pytest.raises(ValueError, match=r"windows \[N, M, L\]"):
        reconstruction_error(encoder, decoder, context.reshape(-1))
    z = torch.zeros(2, LATENT_DIM)
    with pytest.raises(ValueError, match=r"latents must be \[n, Z\]"):
        sci_error(Navigation2DEnv, encoder, decoder, z[0], torch.zeros(2, 2))
    with pytest.raises(ValueError, match="one per latent"):
        sci_error(Navigation2DEnv, encoder, decoder, z, torch.zeros(3, 2))
    with pytest.raises(ValueError, match="at least one True"):
        sci_error(
            Navigation2DEnv, encoder, decoder, z, torch.zeros(2, 2), active=torch.zeros(3).bool()
        )


# ---- all five ------------------------------------------------------------------------------------
def _filled(env_class, tasks, L):
    replay = TaskReplay(capacity_per_task=200, context_length=L)
    replay.extend(collect_transitions(tasks, rollouts_per_task=2, steps=30, seed=0))
    return replay


SMALL = {
    "windows_per_task": 3,
    "num_train_batches": 30,
    "num_test_batches": 30,
    "pairs_per_batch": 6,
    "interpolation_density": 2,
    "max_imagined_latents": 10,
    "rollouts_per_latent": 2,
}


def test_evaluate_oracle_encoder_decoder():
    encoder, decoder = _oracle(Navigation2DEnv)
    tasks = Navigation2DEnv.family.grid([3, 2])
    replay = _filled(Navigation2DEnv, tasks, 12)
    results = evaluate_encoder_decoder(
        Navigation2DEnv, encoder, decoder, replay, tasks, context_length=12, **SMALL
    )
    json.dumps(results)
    assert results["disentanglement_score"] >= 0.95
    assert results["intra_cluster_variance"] < 1e-4
    assert results["reconstruction_error"] < 1e-8
    assert results["sfi_error"] < 1e-3
    assert results["sci_num_latents"] == 9  # 5 x 3 grid of x and y values, less 6 real tasks
    assert results["sci_error"] < 1e-4
    expected = {
        "reconstruction_error/transition",
        "reconstruction_error/reward",
        "sfi_error_var",
        "sfi_error/x_goal",
        "sfi_error/y_goal",
        "sci_error_var",
        "sci_error/abs_error_var",
    }
    assert expected <= set(results)


def test_evaluate_untrained_cartpole_model():
    config = EncoderDecoderConfig(
        latent_dim=LATENT_DIM, context_length=8, encoder_hidden_dim=16, decoder_hidden_dim=16
    )
    trainer = EncoderDecoderTrainer(CartPoleEnv, config, seed=0)
    tasks = CartPoleEnv.family.grid([2, 2])
    results = evaluate_encoder_decoder(
        CartPoleEnv,
        trainer.encoder,
        trainer.decoder,
        _filled(CartPoleEnv, tasks, 8),
        tasks,
        context_length=config.context_length,
        **SMALL,
    )
    json.dumps(results)
    for name in ("disentanglement_score", "intra_cluster_variance", "reconstruction_error"):
        assert math.isfinite(results[name])
    assert 0.0 <= results["disentanglement_score"] <= 1.0
    assert results["sci_error"] is None or results["sci_error"] >= 0


def test_evaluate_refuses_tasks_of_another_family():
    encoder, decoder = _oracle(Navigation2DEnv)
    tasks = CartPoleEnv.family.grid([2, 2])
    replay = _filled(CartPoleEnv, tasks, 8)
    with pytest.raises(ValueError, match=r"family 'cartpole'.*'navigation2d'"):
        evaluate_encoder_decoder(Navigation2DEnv, encoder, decoder, replay, tasks, context_length=8)


def test_metric_result_to_dict():
    result = MetricResult(1.0, 0.5, per_factor={"g": 2.0}, parts={"p": 3.0})
    assert result.to_dict("m") == {"m": 1.0, "m_var": 0.5, "m/g": 2.0, "m/p": 3.0}
    assert MetricResult(1.0).to_dict("m") == {"m": 1.0}
