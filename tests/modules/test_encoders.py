"""Context encoders q(z | c): shapes, causality, products of Gaussians, online GRU, tensordicts."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import set_interaction_type

from metadreamer_rl import keys
from metadreamer_rl.modules import ContextEncoder, context_encoder_module, make_context_encoder
from metadreamer_rl.modules.encoders import (
    MIN_SCALE,
    AttentionContextEncoder,
    GRUContextEncoder,
    ProductOfGaussiansEncoder,
    gaussian_product,
    latent_prior_kl,
)

KINDS = ["gru", "mlp", "attention"]
CLASS_OF = {
    "gru": GRUContextEncoder,
    "mlp": ProductOfGaussiansEncoder,
    "attention": AttentionContextEncoder,
}
# (observation_dim, action_dim): Navigation-2D and CartPole (one-hot actions).
DIMS = [pytest.param(2, 2, id="nav2d-dims"), pytest.param(4, 2, id="cartpole-dims")]


def _context(batch: tuple[int, ...], L: int, S: int, A: int, seed: int = 0) -> list[torch.Tensor]:
    """``observation, action, reward, next_observation`` ``[*batch, L, *]``."""
    g = torch.Generator().manual_seed(seed)
    shape = (*batch, L)
    return [
        torch.randn(*shape, S, generator=g),
        torch.randn(*shape, A, generator=g),
        torch.randn(*shape, 1, generator=g),
        torch.randn(*shape, S, generator=g),
    ]


class TestContextEncoders:
    def _create_mock_encoder(
        self, kind: str, S: int = 2, A: int = 2, Z: int = 3, seed: int = 0
    ) -> ContextEncoder:
        torch.manual_seed(seed)
        return make_context_encoder(
            kind, observation_dim=S, action_dim=A, latent_dim=Z, hidden_dim=16
        )

    @pytest.mark.parametrize("kind", KINDS)
    @pytest.mark.parametrize(("S", "A"), DIMS)
    @pytest.mark.parametrize("batch", [(), (1,), (5,), (2, 3)], ids=str)
    @pytest.mark.parametrize("L", [1, 6])
    def test_shapes_and_positive_scale(self, kind, S, A, batch, L):
        encoder = self._create_mock_encoder(kind, S, A, Z=3)
        assert isinstance(encoder, CLASS_OF[kind])
        assert encoder.context_dim == 2 * S + A + 1
        loc, scale = encoder(*_context(batch, L, S, A))
        assert loc.shape == scale.shape == (*batch, L, 3)
        assert torch.isfinite(loc).all()
        assert (scale > 0).all()
        assert torch.isfinite(latent_prior_kl(loc, scale)).all()

    @pytest.mark.parametrize("kind", KINDS)
    def test_scale_stays_above_the_floor(self, kind):
        encoder = self._create_mock_encoder(kind)
        context = _context((4,), 50, 2, 2)
        context[2] = 1e4 * context[2]  # extreme rewards
        _, scale = encoder(*context)
        # Products of Gaussians shrink with the number of factors: MIN_SCALE / sqrt(t + 1).
        floor = MIN_SCALE / math.sqrt(50) if kind != "gru" else MIN_SCALE
        assert (scale >= floor * (1 - 1e-4)).all()

    @pytest.mark.parametrize("kind", KINDS)
    @pytest.mark.parametrize("t", [0, 3, 8])
    def test_causal(self, kind, t):
        """The posterior after tuple t ignores tuples t+1, ...; later steps do see them."""
        encoder = self._create_mock_encoder(kind)
        L = 10
        context = _context((3,), L, 2, 2, seed=0)
        changed = [c.clone() for c in context]
        noise = _context((3,), L, 2, 2, seed=1)
        for c, n in zip(changed, noise, strict=True):
            c[..., t + 1 :, :] = n[..., t + 1 :, :]
        loc, scale = encoder(*context)
        loc2, scale2 = encoder(*changed)
        torch.testing.assert_close(loc2[..., : t + 1, :], loc[..., : t + 1, :])
        torch.testing.assert_close(scale2[..., : t + 1, :], scale[..., : t + 1, :])
        assert not torch.allclose(loc2[..., t + 1 :, :], loc[..., t + 1 :, :])

    def test_gaussian_product_closed_form(self):
        # Factors N(1, 1), N(3, 4), N(-2, 0.5) along dim -2, in two latent dims (second: N(0, 2)
        # three times).
        loc = torch.tensor([[1.0, 0.0], [3.0, 0.0], [-2.0, 0.0]])
        var = torch.tensor([[1.0, 2.0], [4.0, 2.0], [0.5, 2.0]])
        mean, scale = gaussian_product(loc, var)
        # After 1: N(1, 1). After 2: precision 1 + 1/4 = 1.25, mean (1 + 3/4) / 1.25 = 1.4.
        # After 3: precision 1.25 + 2 = 3.25, mean (1.75 - 4) / 3.25.
        expected_mean = torch.tensor([[1.0, 0.0], [1.4, 0.0], [-2.25 / 3.25, 0.0]])
        expected_scale = torch.tensor(
            [
                [1.0, math.sqrt(2.0)],
                [1 / math.sqrt(1.25), math.sqrt(1.0)],
                [1 / math.sqrt(3.25), math.sqrt(2.0 / 3.0)],
            ]
        )
        torch.testing.assert_close(mean, expected_mean)
        torch.testing.assert_close(scale, expected_scale)

    def test_gaussian_product_along_other_dim(self):
        loc = torch.tensor([[1.0, 3.0]])  # factors along dim -1
        var = torch.tensor([[1.0, 4.0]])
        mean, scale = gaussian_product(loc, var, dim=-1)
        torch.testing.assert_close(mean, torch.tensor([[1.0, 1.4]]))
        torch.testing.assert_close(scale, torch.tensor([[1.0, 1 / math.sqrt(1.25)]]))

    def test_gaussian_product_of_identical_factors(self):
        loc = torch.full((5, 1), 0.7)
        var = torch.full((5, 1), 2.0)
        mean, scale = gaussian_product(loc, var)
        torch.testing.assert_close(mean, loc)
        torch.testing.assert_close(scale[:, 0], (2.0 / torch.arange(1.0, 6.0)).sqrt())

    def test_pog_is_permutation_invariant_at_the_last_step(self):
        encoder = self._create_mock_encoder("mlp", S=4, A=2)
        context = _context((3,), 12, 4, 2)
        perm = torch.randperm(12, generator=torch.Generator().manual_seed(0))
        permuted = [c[..., perm, :] for c in context]
        loc, scale = encoder(*context)
        loc_p, scale_p = encoder(*permuted)
        torch.testing.assert_close(loc_p[..., -1, :], loc[..., -1, :], rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(scale_p[..., -1, :], scale[..., -1, :], rtol=1e-5, atol=1e-5)
        # The permutation was not trivial: the running posteriors differ before the end.
        assert not torch.allclose(loc_p[..., 0, :], loc[..., 0, :])

    def test_pog_first_step_is_the_first_factor(self):
        """One tuple: the product is that tuple's own Gaussian, whatever follows."""
        encoder = self._create_mock_encoder("mlp")
        context = _context((2,), 5, 2, 2)
        loc, scale = encoder(*context)
        loc1, scale1 = encoder(*[c[..., :1, :] for c in context])
        torch.testing.assert_close(loc1[..., 0, :], loc[..., 0, :])
        torch.testing.assert_close(scale1[..., 0, :], scale[..., 0, :])

    @pytest.mark.parametrize(("S", "A"), DIMS)
    def test_gru_step_reproduces_forward(self, S, A):
        encoder = self._create_mock_encoder("gru", S, A)
        B, L = 4, 7
        context = _context((B,), L, S, A)
        loc, scale = encoder(*context)
        hidden = None
        for t in range(L):
            loc_t, scale_t, hidden = encoder.step(*[c[:, t] for c in context], hidden)
            assert loc_t.shape == scale_t.shape == (B, 3)
            assert hidden.shape == (1, B, encoder.hidden_dim)
            torch.testing.assert_close(loc_t, loc[:, t], rtol=1e-5, atol=1e-6)
            torch.testing.assert_close(scale_t, scale[:, t], rtol=1e-5, atol=1e-6)

    @pytest.mark.parametrize("kind", KINDS)
    def test_context_encoder_module_keys(self, kind):
        encoder = self._create_mock_encoder(kind, S=4, A=2)
        module = context_encoder_module(encoder)
        in_keys = [
            keys.OBSERVATION,
            keys.ACTION,
            (keys.NEXT, keys.REWARD),
            (keys.NEXT, keys.OBSERVATION),
        ]
        assert set(module.in_keys) == set(in_keys)
        assert set(module.out_keys) >= {keys.LATENT_LOC, keys.LATENT_SCALE, keys.LATENT_SAMPLE}
        obs, act, rew, nxt = _context((3,), 5, 4, 2)
        td = TensorDict(
            {
                keys.OBSERVATION: obs,
                keys.ACTION: act,
                keys.NEXT: {keys.REWARD: rew, keys.OBSERVATION: nxt},
            },
            batch_size=[3, 5],
        )
        with set_interaction_type("deterministic"):
            out = module(td.clone())
        loc, scale = encoder(obs, act, rew, nxt)
        torch.testing.assert_close(out[keys.LATENT_LOC], loc)
        torch.testing.assert_close(out[keys.LATENT_SCALE], scale)
        torch.testing.assert_close(out[keys.LATENT_SAMPLE], loc)  # the mode
        with set_interaction_type("random"):
            torch.manual_seed(0)
            sampled = module(td.clone())[keys.LATENT_SAMPLE]
        assert sampled.shape == loc.shape
        assert not torch.allclose(sampled, loc)

    @pytest.mark.parametrize("kind", KINDS)
    def test_context_encoder_module_refuses_tasks_given_as_time(self, kind):
        encoder = self._create_mock_encoder(kind, S=4, A=2)
        module = context_encoder_module(encoder)
        obs, act, rew, nxt = _context((), 3, 4, 2)
        step = TensorDict(  # one step of 3 different tasks, as a collector batch holds it
            {
                keys.OBSERVATION: obs,
                keys.ACTION: act,
                keys.NEXT: {keys.REWARD: rew, keys.OBSERVATION: nxt},
                keys.TASK_ID: torch.tensor([0, 1, 2]),
            },
            batch_size=[3],
        )
        with pytest.raises(ValueError, match="mixes tasks"):
            module(step.clone())
        out = module(step.unsqueeze(-1))  # [3, 1]: three contexts of one transition each
        assert out[keys.LATENT_LOC].shape == (3, 1, encoder.latent_dim)
        one_task = step.clone()
        one_task[keys.TASK_ID] = torch.zeros(3, dtype=torch.int64)
        assert module(one_task)[keys.LATENT_LOC].shape == (3, encoder.latent_dim)
        with pytest.raises(ValueError, match="needs a time dimension"):
            module(step[0])

    @pytest.mark.parametrize("kind", KINDS)
    @pytest.mark.parametrize("bad", ["observation", "next_observation", "action", "reward"])
    def test_wrong_context_width_raises(self, kind, bad):
        encoder = self._create_mock_encoder(kind, S=2, A=2)
        context = dict(
            zip(
                ("observation", "action", "reward", "next_observation"),
                _context((3,), 5, 2, 2),
                strict=True,
            )
        )
        context[bad] = torch.cat([context[bad], context[bad][..., :1]], dim=-1)  # one too wide
        with pytest.raises(ValueError, match=r"\[\.\.\., L, 7\].*widths"):
            encoder(**context)

    @pytest.mark.parametrize("kind", KINDS)
    def test_context_without_window_dim_raises(self, kind):
        encoder = self._create_mock_encoder(kind, S=2, A=2)
        context = [c[0, 0] for c in _context((3,), 5, 2, 2)]  # a single flat tuple [D]
        with pytest.raises(ValueError, match="context tuples must be"):
            encoder(*context)

    def test_unknown_kind_raises(self):
        with pytest.raises(ValueError, match="unknown encoder kind 'lstm'"):
            make_context_encoder("lstm", observation_dim=2, action_dim=2)

    @pytest.mark.parametrize(("latent_dim", "hidden_dim"), [(0, 16), (3, 0), (-1, 16)])
    def test_non_positive_sizes_raise(self, latent_dim, hidden_dim):
        with pytest.raises(ValueError, match="must be positive"):
            make_context_encoder(
                "gru",
                observation_dim=2,
                action_dim=2,
                latent_dim=latent_dim,
                hidden_dim=hidden_dim,
            )

    def test_attention_heads_must_divide_width(self):
        with pytest.raises(ValueError, match="divisible by num_heads"):
            make_context_encoder(
                "attention", observation_dim=2, action_dim=2, hidden_dim=10, num_heads=4
            )

    def test_latent_prior_kl_closed_form(self):
        loc = torch.tensor([0.0, 1.0, 0.0])
        scale = torch.tensor([1.0, 1.0, 2.0])
        expected = torch.tensor([0.0, 0.5, 0.5 * (4 - 1) - math.log(2.0)])
        torch.testing.assert_close(latent_prior_kl(loc, scale), expected)


class _SpeedFeatures(torch.nn.Module):
    """A toy family feature: the squared change of the first observation entry."""

    dim = 1

    def forward(self, observation, action, reward, next_observation):
        return (next_observation[..., :1] - observation[..., :1]).square()


class TestContextFeatures:
    @pytest.mark.parametrize("kind", KINDS)
    def test_features_are_appended_to_every_tuple(self, kind):
        encoder = make_context_encoder(
            kind, observation_dim=2, action_dim=2, hidden_dim=16, features=_SpeedFeatures()
        )
        assert encoder.context_dim == 2 * 2 + 2 + 1 + 1
        context = _context((3,), 5, 2, 2)
        tuples = encoder.context_tuples(*context)
        torch.testing.assert_close(tuples[..., -1:], _SpeedFeatures()(*context))
        loc, scale = encoder(*context)
        assert loc.shape == scale.shape == (3, 5, 4)

    def test_online_gru_step_reads_the_features(self):
        torch.manual_seed(0)
        encoder = make_context_encoder(
            "gru", observation_dim=2, action_dim=2, hidden_dim=16, features=_SpeedFeatures()
        )
        context = _context((3,), 4, 2, 2)
        loc, _ = encoder(*context)
        hidden = None
        for t in range(4):
            online, _, hidden = encoder.step(*[c[:, t] for c in context], hidden)
        torch.testing.assert_close(online, loc[:, -1])

    @pytest.mark.parametrize("dim", [None, -1, 1.5, True])
    def test_features_without_an_int_dim_are_refused(self, dim):
        features = _SpeedFeatures()
        features.dim = dim
        with pytest.raises(ValueError, match="non-negative int attribute 'dim'"):
            make_context_encoder("gru", observation_dim=2, action_dim=2, features=features)

    def test_features_of_the_wrong_shape_are_refused(self):
        features = _SpeedFeatures()
        features.dim = 2  # declares two, returns one
        encoder = make_context_encoder("gru", observation_dim=2, action_dim=2, features=features)
        with pytest.raises(ValueError, match=r"_SpeedFeatures must return features \(3, 5, 2\)"):
            encoder(*_context((3,), 5, 2, 2))
