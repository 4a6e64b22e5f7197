"""The encoder-decoder objective (Eq. 3-6): loss terms, weights, keys, gradients, cluster losses."""

from __future__ import annotations

import math
import re

import pytest
import torch
from tensordict import TensorDict

from metadreamer_rl import keys
from metadreamer_rl.families import CartPoleEnv, MetaEnv, Navigation2DEnv, Walker2DEnv
from metadreamer_rl.modules import make_context_encoder, make_decoder
from metadreamer_rl.modules.encoders import latent_prior_kl
from metadreamer_rl.objectives import ContextVAELoss, cluster_losses

LOSS_KEYS = ("loss_transition", "loss_reward", "loss_kl", "loss_intra", "loss_inter")
DIAGNOSTIC_KEYS = (
    "transition_error",
    "reward_error",
    "reconstruction_error",
    "kl",
    "intra",
    "inter",
    "num_active_dims",
)


def _kl_per_dim(out, latent_dim: int) -> torch.Tensor:
    assert f"kl_dim_{latent_dim}" not in out
    return torch.stack([out[f"kl_dim_{i}"] for i in range(latent_dim)])


WEIGHTS = ("beta", "alpha_transition", "alpha_reward", "alpha_intra", "alpha_inter")
# The loss term each weight multiplies.
TERM_OF = {
    "beta": "loss_kl",
    "alpha_transition": "loss_transition",
    "alpha_reward": "loss_reward",
    "alpha_intra": "loss_intra",
    "alpha_inter": "loss_inter",
}
ENV_CLASSES = [
    pytest.param(Navigation2DEnv, id="navigation2d"),
    pytest.param(CartPoleEnv, id="cartpole"),
]
ENCODER_KINDS = ["gru", "mlp", "attention"]


class _BlindEncoder(torch.nn.Module):
    """A context encoder whose posterior is the prior whatever the context."""

    def __init__(self, latent_dim: int) -> None:
        super().__init__()
        self.latent_dim = latent_dim

    def forward(self, observation, action, reward, next_observation):
        shape = (*observation.shape[:-1], self.latent_dim)
        return torch.zeros(shape), torch.ones(shape)


class TestContextVAELoss:
    LATENT_DIM = 3

    def _create_mock_encoder(self, env_class: type[MetaEnv], kind: str = "gru", seed: int = 0):
        torch.manual_seed(seed)
        return make_context_encoder(
            kind,
            observation_dim=env_class.state_dim,
            action_dim=env_class.action_dim,
            latent_dim=self.LATENT_DIM,
            hidden_dim=16,
        )

    def _create_mock_decoder(self, env_class: type[MetaEnv], seed: int = 1):
        torch.manual_seed(seed)
        return make_decoder(env_class, latent_dim=self.LATENT_DIM, hidden_dim=16)

    def _create_mock_loss(
        self, env_class: type[MetaEnv], kind: str = "gru", **weights
    ) -> ContextVAELoss:
        return ContextVAELoss(
            self._create_mock_encoder(env_class, kind),
            self._create_mock_decoder(env_class),
            **weights,
        )

    def _create_mock_data(
        self, env_class: type[MetaEnv], N: int = 3, M: int = 2, L: int = 5, seed: int = 0
    ) -> TensorDict:
        """Context windows ``[N, M, L]``: N tasks (ids 10, 11, ...), M windows each."""
        g = torch.Generator().manual_seed(seed)
        S, A = env_class.state_dim, env_class.action_dim
        shape = (N, M, L)
        observation = 0.1 * torch.randn(*shape, S, generator=g)
        if env_class is CartPoleEnv:
            index = torch.randint(A, shape, generator=g)
            action = torch.nn.functional.one_hot(index, A)
        else:
            action = 2 * torch.rand(*shape, A, generator=g) - 1
        task_id = (10 + torch.arange(N))[:, None, None].expand(shape).clone()
        return TensorDict(
            {
                keys.OBSERVATION: observation,
                keys.ACTION: action,
                keys.TASK_ID: task_id,
                keys.NEXT: {
                    keys.OBSERVATION: observation + 0.05 * torch.randn(*shape, S, generator=g),
                    keys.REWARD: torch.randn(*shape, 1, generator=g),
                },
            },
            batch_size=shape,
        )

    @staticmethod
    def _seeded(loss: ContextVAELoss, td: TensorDict, seed: int = 123) -> TensorDict:
        torch.manual_seed(seed)
        return loss(td)

    @staticmethod
    def _total(out: TensorDict) -> torch.Tensor:
        return sum(out[k] for k in LOSS_KEYS)

    @pytest.mark.parametrize("env_class", ENV_CLASSES)
    @pytest.mark.parametrize("kind", ENCODER_KINDS)
    def test_output_keys_and_shapes(self, env_class, kind):
        loss = self._create_mock_loss(env_class, kind)
        out = loss(self._create_mock_data(env_class))
        per_dim = {f"kl_dim_{i}" for i in range(self.LATENT_DIM)}
        assert set(out.keys()) == set(LOSS_KEYS) | set(DIAGNOSTIC_KEYS) | per_dim
        assert list(loss.out_keys) == list(LOSS_KEYS)
        assert out.batch_size == torch.Size([])
        for key in LOSS_KEYS:
            assert out[key].shape == (), key
            assert torch.isfinite(out[key]), key
            assert out[key] >= 0, key
            # Navigation-2D's transition is the known law: no parameter, so no gradient.
            learnable = not (key == "loss_transition" and env_class is Navigation2DEnv)
            assert out[key].requires_grad == learnable, key
        for key in DIAGNOSTIC_KEYS:
            assert not out[key].requires_grad, key
        assert all(value.shape == () for value in out.values())  # what loggers expect
        kl_per_dim = _kl_per_dim(out, self.LATENT_DIM)
        torch.testing.assert_close(out["kl"], kl_per_dim.sum())
        torch.testing.assert_close(
            out["reconstruction_error"], out["transition_error"] + out["reward_error"]
        )
        active = (kl_per_dim > loss.active_kl_threshold).sum().float()
        torch.testing.assert_close(out["num_active_dims"], active)

    @pytest.mark.parametrize("env_class", ENV_CLASSES)
    @pytest.mark.parametrize("kind", ENCODER_KINDS)
    @pytest.mark.parametrize(
        "weights",
        [
            {},
            {
                "beta": 2.5,
                "alpha_transition": 0.3,
                "alpha_reward": 1.7,
                "alpha_intra": 0.2,
                "alpha_inter": 3.0,
                "sigma": 100.0,  # large, so that the inter hinge is active and non-zero
            },
        ],
        ids=["default", "custom"],
    )
    def test_sum_is_eq6(self, env_class, kind, weights):
        loss = self._create_mock_loss(env_class, kind, **weights)
        td = self._create_mock_data(env_class, L=6)
        L = td.shape[-1]
        out = self._seeded(loss, td)
        eq6 = (
            loss.alpha_transition * L * out["transition_error"]
            + loss.alpha_reward * L * out["reward_error"]
            + loss.beta * out["kl"]
            + loss.alpha_intra * out["intra"]
            + loss.alpha_inter * out["inter"]
        )
        torch.testing.assert_close(self._total(out).detach(), eq6)
        if weights:
            assert out["inter"] > 0

    @pytest.mark.parametrize("env_class", ENV_CLASSES)
    @pytest.mark.parametrize("kind", ENCODER_KINDS)
    def test_terms_recomputed_independently(self, env_class, kind):
        """Every term from the encoder, the decoder and the same latent noise, by hand."""
        sigma = 50.0
        loss = self._create_mock_loss(env_class, kind, beta=1.5, sigma=sigma)
        td = self._create_mock_data(env_class, N=3, M=4, L=5)
        N, M, L = td.shape
        out = self._seeded(loss, td, seed=7)

        with torch.no_grad():
            torch.manual_seed(7)
            loc, scale = loss.encoder(
                td[keys.OBSERVATION],
                td[keys.ACTION],
                td[keys.NEXT, keys.REWARD],
                td[keys.NEXT, keys.OBSERVATION],
            )
            loc, scale = loc[..., -1, :], scale[..., -1, :]  # [N, M, Z]
            z = loc + scale * torch.randn_like(scale)
            next_obs, reward = loss.decoder(
                td[keys.OBSERVATION], td[keys.ACTION], z[..., None, :].expand(N, M, L, -1)
            )
            transition_error = (next_obs - td[keys.NEXT, keys.OBSERVATION]).square().sum(-1).mean()
            reward_error = (reward - td[keys.NEXT, keys.REWARD]).square().sum(-1).mean()
            kl_per_dim = latent_prior_kl(loc, scale).mean((0, 1))
            means = loc.mean(1)  # [N, Z], the windows of each task
            intra = (loc - means[:, None]).norm(dim=-1).mean()
            gaps = [(means[i] - means[j]).norm() for i in range(N) for j in range(i + 1, N)]
            inter = torch.stack([(sigma - g).clamp(0, sigma) for g in gaps]).mean()

        torch.testing.assert_close(out["transition_error"], transition_error)
        torch.testing.assert_close(out["reward_error"], reward_error)
        torch.testing.assert_close(_kl_per_dim(out, kl_per_dim.numel()), kl_per_dim)
        torch.testing.assert_close(out["intra"], intra)
        torch.testing.assert_close(out["inter"], inter)
        torch.testing.assert_close(out["loss_transition"].detach(), L * transition_error)
        torch.testing.assert_close(out["loss_reward"].detach(), L * reward_error)
        torch.testing.assert_close(out["loss_kl"].detach(), 1.5 * kl_per_dim.sum())

    @pytest.mark.parametrize("env_class", ENV_CLASSES)
    @pytest.mark.parametrize("weight", WEIGHTS)
    @pytest.mark.parametrize("factor", [0.0, 0.5, 3.0])
    def test_each_weight_scales_only_its_term(self, env_class, weight, factor):
        base = {"beta": 2.0, "sigma": 100.0}  # sigma large: loss_inter is non-zero
        reference = self._create_mock_loss(env_class, **base)
        td = self._create_mock_data(env_class)
        out = self._seeded(reference, td)
        scaled_weights = {**base, weight: factor * getattr(reference, weight)}
        scaled = ContextVAELoss(reference.encoder, reference.decoder, **scaled_weights)
        out_scaled = self._seeded(scaled, td)
        for key in LOSS_KEYS:
            assert out[key] > 0, key
            expected = factor * out[key] if key == TERM_OF[weight] else out[key]
            torch.testing.assert_close(out_scaled[key], expected, msg=key)
        for key in DIAGNOSTIC_KEYS:  # the unweighted diagnostics do not move
            torch.testing.assert_close(out_scaled[key], out[key], msg=key)

    @pytest.mark.parametrize("L", [1, 4, 9])
    def test_reconstruction_is_summed_over_the_window(self, L):
        """The weighted reconstruction terms are L times the per-transition errors."""
        loss = self._create_mock_loss(Navigation2DEnv, "mlp", alpha_transition=0.5)
        out = self._seeded(loss, self._create_mock_data(Navigation2DEnv, L=L))
        torch.testing.assert_close(
            out["loss_transition"].detach(), 0.5 * L * out["transition_error"]
        )
        torch.testing.assert_close(out["loss_reward"].detach(), L * out["reward_error"])

    @pytest.mark.parametrize("env_class", ENV_CLASSES)
    @pytest.mark.parametrize("kind", ENCODER_KINDS)
    def test_set_keys_remaps_every_accepted_key(self, env_class, kind):
        # Leaving terminal transitions out makes the loss read every accepted key.
        loss = self._create_mock_loss(env_class, kind, fit_terminal_transitions=False)
        td = self._with_terminated(self._create_mock_data(env_class))
        expected = self._seeded(loss, td)

        remap = {
            "observation": "obs",
            "action": ("agent", "act"),
            "reward": ("nxt", "rew"),
            "next_observation": ("nxt", "obs"),
            "task_id": "tid",
            "terminated": ("nxt", "term"),
        }
        defaults = ContextVAELoss.default_keys()
        assert set(remap) == set(ContextVAELoss._AcceptedKeys.__dataclass_fields__)
        renamed = TensorDict({}, batch_size=td.batch_size)
        for name, new_key in remap.items():
            renamed.set(new_key, td.get(getattr(defaults, name)))
        loss.set_keys(**remap)
        assert loss.in_keys == [remap[n] for n in ContextVAELoss._AcceptedKeys.__dataclass_fields__]
        out = self._seeded(loss, renamed)
        for key in (*LOSS_KEYS, *DIAGNOSTIC_KEYS):
            torch.testing.assert_close(out[key], expected[key], msg=key)
        loc, scale = loss.infer(renamed)
        assert loc.shape == scale.shape == (*td.shape[:-1], self.LATENT_DIM)
        # The old keys are no longer read.
        with pytest.raises(KeyError, match="obs"):
            loss(td)

    def test_set_keys_rejects_unknown_key(self):
        loss = self._create_mock_loss(Navigation2DEnv)
        with pytest.raises(ValueError, match="not_a_key"):
            loss.set_keys(not_a_key="x")

    @pytest.mark.parametrize(
        ("name", "key"),
        [
            ("observation", keys.OBSERVATION),
            ("action", keys.ACTION),
            ("reward", (keys.NEXT, keys.REWARD)),
            ("next_observation", (keys.NEXT, keys.OBSERVATION)),
            ("task_id", keys.TASK_ID),
        ],
    )
    def test_missing_key_raises_naming_it(self, name, key):
        loss = self._create_mock_loss(Navigation2DEnv)
        td = self._create_mock_data(Navigation2DEnv)
        del td[key]
        with pytest.raises(KeyError, match=re.escape(repr(key))) as info:
            loss(td)
        assert name in str(info.value)

    @pytest.mark.parametrize("env_class", ENV_CLASSES)
    @pytest.mark.parametrize("kind", ENCODER_KINDS)
    def test_gradients_reach_encoder_and_decoder(self, env_class, kind):
        loss = self._create_mock_loss(env_class, kind, sigma=100.0)
        out = loss(self._create_mock_data(env_class))
        self._total(out).backward()

        def grad_norm(module: torch.nn.Module) -> float:
            params = list(module.parameters())
            assert params, f"{type(module).__name__} has no parameters"
            assert all(p.grad is not None for p in params)
            return sum(p.grad.abs().sum().item() for p in params)

        assert grad_norm(loss.encoder) > 0
        assert grad_norm(loss.decoder.reward) > 0
        param_net = loss.decoder.transition.param_net
        if env_class is CartPoleEnv:
            assert grad_norm(param_net) > 0
        else:  # Navigation-2D's transition is fully known: nothing to learn there
            assert param_net is None
            assert not list(loss.decoder.transition.parameters())

    @pytest.mark.parametrize("weight", [*WEIGHTS, "sigma"])
    @pytest.mark.parametrize("value", [-1.0, -1e-6, math.nan, math.inf])
    def test_bad_weights_raise(self, weight, value):
        encoder = self._create_mock_encoder(Navigation2DEnv)
        decoder = self._create_mock_decoder(Navigation2DEnv)
        with pytest.raises(ValueError, match=weight):
            ContextVAELoss(encoder, decoder, **{weight: value})

    def test_zero_weights_are_allowed(self):
        loss = self._create_mock_loss(
            Navigation2DEnv, beta=0.0, alpha_intra=0.0, alpha_inter=0.0, sigma=0.0
        )
        out = loss(self._create_mock_data(Navigation2DEnv))
        for key in ("loss_kl", "loss_intra", "loss_inter"):
            assert out[key] == 0, key

    def test_task_id_shape_mismatch_raises(self):
        loss = self._create_mock_loss(Navigation2DEnv)
        td = self._create_mock_data(Navigation2DEnv)
        td.set(keys.TASK_ID, td.get(keys.TASK_ID)[..., None].expand(*td.shape, 2).clone())
        with pytest.raises(ValueError, match="task_id must have the batch shape"):
            loss(td)

    def test_needs_context_windows(self):
        loss = self._create_mock_loss(Navigation2DEnv)
        td = self._create_mock_data(Navigation2DEnv)[0, 0]  # [L]: no window dimension
        with pytest.raises(ValueError, match="context windows"):
            loss(td)

    @pytest.mark.parametrize("batch", [(4,), (3, 2)])
    def test_any_leading_batch_shape(self, batch):
        loss = self._create_mock_loss(Navigation2DEnv)
        td = self._create_mock_data(Navigation2DEnv, N=3, M=2, L=5).reshape(-1, 5)
        td = td[: math.prod(batch)].reshape(*batch, 5)
        out = loss(td)
        assert all(torch.isfinite(out[k]) for k in LOSS_KEYS)

    @pytest.mark.parametrize("kind", ENCODER_KINDS)
    def test_infer_returns_last_step_posterior(self, kind):
        loss = self._create_mock_loss(CartPoleEnv, kind)
        td = self._create_mock_data(CartPoleEnv, N=2, M=3, L=7)
        loc, scale = loss.infer(td)
        full_loc, full_scale = loss.encoder(
            td[keys.OBSERVATION],
            td[keys.ACTION],
            td[keys.NEXT, keys.REWARD],
            td[keys.NEXT, keys.OBSERVATION],
        )
        assert loc.shape == scale.shape == (2, 3, self.LATENT_DIM)
        torch.testing.assert_close(loc, full_loc[..., -1, :])
        torch.testing.assert_close(scale, full_scale[..., -1, :])
        # ... and not, say, the first step.
        assert not torch.allclose(loc, full_loc[..., 0, :])

    @pytest.mark.parametrize("min_context", [1, 4])
    def test_min_context_trains_the_posterior_of_a_random_prefix(self, min_context):
        loss = self._create_mock_loss(Navigation2DEnv, "gru")
        loss.min_context = min_context
        td = self._create_mock_data(Navigation2DEnv, N=2, M=3, L=7)
        loc, scale = loss.encoder(
            td[keys.OBSERVATION],
            td[keys.ACTION],
            td[keys.NEXT, keys.REWARD],
            td[keys.NEXT, keys.OBSERVATION],
        )  # [N, M, L, Z]
        torch.manual_seed(5)
        last = torch.randint(min_context - 1, 7, (2, 3))  # the draw the loss makes first
        assert last.min() >= min_context - 1
        pick = last[..., None, None].expand(2, 3, 1, self.LATENT_DIM)
        expected = latent_prior_kl(loc.gather(-2, pick), scale.gather(-2, pick)).sum(-1).mean()
        out = self._seeded(loss, td, seed=5)
        torch.testing.assert_close(out["kl"], expected)
        # infer still reads the posterior after the whole window.
        torch.testing.assert_close(loss.infer(td)[0], loc[..., -1, :])

    def test_min_context_of_the_window_length_is_the_whole_window(self):
        loss = self._create_mock_loss(Navigation2DEnv, "gru")
        td = self._create_mock_data(Navigation2DEnv, L=5)
        reference = self._seeded(loss, td)
        loss.min_context = 5
        torch.testing.assert_close(self._seeded(loss, td)["kl"], reference["kl"])

    @pytest.mark.parametrize("value", [0, -1, 2.5])
    def test_bad_min_context_raises(self, value):
        with pytest.raises(ValueError, match="min_context"):
            ContextVAELoss(
                self._create_mock_encoder(Navigation2DEnv),
                self._create_mock_decoder(Navigation2DEnv),
                min_context=value,
            )

    @staticmethod
    def _with_terminated(td: TensorDict, every: int = 3) -> TensorDict:
        terminated = torch.zeros(*td.shape, 1, dtype=torch.bool)
        terminated[..., every - 1 :: every, :] = True
        td.set((keys.NEXT, keys.TERMINATED), terminated)
        return td

    def test_terminal_transitions_left_out_of_the_next_state_error(self):
        td = self._with_terminated(self._create_mock_data(Navigation2DEnv))
        terminal = td[keys.NEXT, keys.TERMINATED].squeeze(-1)
        moved = td.clone()
        moved[keys.NEXT, keys.OBSERVATION][terminal] += 5.0  # a crash's jump
        # An encoder blind to its context, so that only the decoder's targets move.
        decoder = self._create_mock_decoder(Navigation2DEnv)
        kept = ContextVAELoss(_BlindEncoder(self.LATENT_DIM), decoder)
        left_out = ContextVAELoss(
            _BlindEncoder(self.LATENT_DIM), decoder, fit_terminal_transitions=False
        )
        for name in ("transition_error", "reward_error"):
            torch.testing.assert_close(
                self._seeded(left_out, moved)[name], self._seeded(left_out, td)[name]
            )
        assert (
            self._seeded(kept, moved)["transition_error"]
            > self._seeded(kept, td)["transition_error"] + 1.0
        )
        # The reward of a terminal transition still counts.
        moved[keys.NEXT, keys.REWARD][terminal] += 5.0
        assert (
            self._seeded(left_out, moved)["reward_error"]
            > self._seeded(left_out, td)["reward_error"] + 1.0
        )

    def test_without_terminal_transitions_both_settings_agree(self):
        td = self._with_terminated(self._create_mock_data(Navigation2DEnv), every=10**6)
        kept = self._create_mock_loss(Navigation2DEnv)
        left_out = self._create_mock_loss(Navigation2DEnv, fit_terminal_transitions=False)
        for name in ("transition_error", "reward_error", "kl"):
            torch.testing.assert_close(
                self._seeded(left_out, td)[name], self._seeded(kept, td)[name]
            )

    def test_leaving_terminal_transitions_out_needs_the_terminated_key(self):
        loss = self._create_mock_loss(Navigation2DEnv, fit_terminal_transitions=False)
        assert (keys.NEXT, keys.TERMINATED) in loss.in_keys
        with pytest.raises(KeyError, match="terminated"):
            loss(self._create_mock_data(Navigation2DEnv))

    def _mlp_decoder_loss(self, reward_trains_transition: bool) -> ContextVAELoss:
        """A Walker-2D loss: its transition is a network (Navigation-2D's physics-informed one
        has no parameters)."""
        torch.manual_seed(1)
        decoder = make_decoder(
            Walker2DEnv, latent_dim=self.LATENT_DIM, hidden_dim=16, physics=False
        )
        return ContextVAELoss(
            self._create_mock_encoder(Walker2DEnv),
            decoder,
            reward_trains_transition=reward_trains_transition,
        )

    @pytest.mark.parametrize("reward_trains_transition", [True, False])
    def test_reward_error_reaches_the_transition_model_only_if_asked(
        self, reward_trains_transition
    ):
        loss = self._mlp_decoder_loss(reward_trains_transition)
        td = self._create_mock_data(Walker2DEnv)
        reward_loss = self._seeded(loss, td)["loss_reward"]
        transition = list(loss.decoder.transition.parameters())
        grads = torch.autograd.grad(reward_loss, transition, allow_unused=True)
        reached = any(g is not None and bool(g.abs().sum() > 0) for g in grads)
        assert reached is reward_trains_transition
        # The reward model and the encoder learn from the reward either way.
        others = [*loss.decoder.reward.parameters(), *loss.encoder.parameters()]
        grads = torch.autograd.grad(
            self._seeded(loss, td)["loss_reward"], others, allow_unused=True
        )
        n_reward = len(list(loss.decoder.reward.parameters()))
        assert any(g is not None and bool(g.abs().sum() > 0) for g in grads[:n_reward])
        assert any(g is not None and bool(g.abs().sum() > 0) for g in grads[n_reward:])
        # Only gradients differ: the errors are the same under both settings.
        other = self._mlp_decoder_loss(not reward_trains_transition)
        other.load_state_dict(loss.state_dict())
        for name in ("transition_error", "reward_error"):
            torch.testing.assert_close(self._seeded(other, td)[name], self._seeded(loss, td)[name])

    @pytest.mark.parametrize("reward_trains_latent", [True, False])
    def test_reward_error_reaches_the_encoder_only_if_asked(self, reward_trains_latent):
        torch.manual_seed(1)
        decoder = make_decoder(
            Walker2DEnv, latent_dim=self.LATENT_DIM, hidden_dim=16, physics=False
        )
        loss = ContextVAELoss(
            self._create_mock_encoder(Walker2DEnv),
            decoder,
            reward_trains_transition=False,  # else the reward reaches z through s'
            reward_trains_latent=reward_trains_latent,
        )
        td = self._create_mock_data(Walker2DEnv)
        out = self._seeded(loss, td)
        encoder = list(loss.encoder.parameters())
        grads = torch.autograd.grad(out["loss_reward"], encoder, allow_unused=True)
        reached = any(g is not None and bool(g.abs().sum() > 0) for g in grads)
        assert reached is reward_trains_latent
        # The reward model learns either way, and the transition error still trains the encoder.
        reward_grads = torch.autograd.grad(
            self._seeded(loss, td)["loss_reward"], list(loss.decoder.reward.parameters())
        )
        assert any(bool(g.abs().sum() > 0) for g in reward_grads)
        grads = torch.autograd.grad(self._seeded(loss, td)["loss_transition"], encoder)
        assert any(bool(g.abs().sum() > 0) for g in grads)

    def test_loss_uses_the_latent_noise(self):
        """Different noise seeds give different reconstructions, same KL and cluster terms."""
        loss = self._create_mock_loss(Navigation2DEnv)
        td = self._create_mock_data(Navigation2DEnv)
        a, b = self._seeded(loss, td, seed=1), self._seeded(loss, td, seed=2)
        assert a["loss_reward"] != b["loss_reward"]
        for key in ("loss_kl", "loss_intra", "loss_inter"):
            torch.testing.assert_close(a[key], b[key], msg=key)


class TestClusterLosses:
    # Task 7: latents (0, 0), (2, 0); mean (1, 0); both at distance 1.
    # Task 3: latents (0, 3), (0, 7); mean (0, 5); both at distance 2.
    # Means are sqrt(1 + 25) = sqrt(26) apart.
    LATENTS = torch.tensor([[0.0, 0.0], [0.0, 3.0], [2.0, 0.0], [0.0, 7.0]])
    TASK_IDS = torch.tensor([7, 3, 7, 3])  # interleaved, not sorted, not contiguous

    @pytest.mark.parametrize(
        ("sigma", "expected_inter"),
        [
            (1.0, 0.0),  # hinge inactive: the means are farther apart than sigma
            (5.0, 0.0),
            (6.0, 6.0 - math.sqrt(26.0)),  # hinge active
            (10.0, 10.0 - math.sqrt(26.0)),
        ],
    )
    def test_hand_example(self, sigma, expected_inter):
        intra, inter = cluster_losses(self.LATENTS, self.TASK_IDS, sigma=sigma)
        assert intra.item() == pytest.approx((1.0 + 2.0) / 2, abs=1e-5)
        assert inter.item() == pytest.approx(expected_inter, abs=1e-5)

    def test_three_tasks_average_over_pairs(self):
        # Means at 0, 1 and 3 on a line; sigma = 2.5: hinges 1.5, 0 (gap 3), 0.5 (gap 2).
        latents = torch.tensor([[0.0], [1.0], [3.0]])
        intra, inter = cluster_losses(latents, torch.tensor([0, 1, 2]), sigma=2.5)
        assert intra.item() == pytest.approx(0.0, abs=1e-5)
        assert inter.item() == pytest.approx((1.5 + 0.0 + 0.5) / 3, abs=1e-5)

    def test_hinge_is_clipped_at_sigma(self):
        latents = torch.tensor([[1.0, 1.0], [1.0, 1.0]])  # coinciding means
        intra, inter = cluster_losses(latents, torch.tensor([0, 1]), sigma=0.7)
        assert inter.item() == pytest.approx(0.7, abs=1e-5)
        assert intra.item() == pytest.approx(0.0, abs=1e-5)

    def test_single_task_has_no_inter_loss(self):
        latents = torch.tensor([[0.0, 0.0], [3.0, 4.0]])
        intra, inter = cluster_losses(latents, torch.tensor([5, 5]), sigma=10.0)
        assert inter.item() == 0.0
        assert intra.item() == pytest.approx(2.5, abs=1e-5)  # both 2.5 from the mean (1.5, 2)

    def test_gradient_is_finite_when_latents_coincide(self):
        latents = torch.zeros(4, 2, requires_grad=True)
        intra, inter = cluster_losses(latents, torch.tensor([0, 0, 1, 1]), sigma=1.0)
        (intra + inter).backward()
        assert torch.isfinite(latents.grad).all()

    def test_intra_pulls_together_inter_pushes_apart(self):
        latents = self.LATENTS.clone().requires_grad_(True)
        intra, _ = cluster_losses(latents, self.TASK_IDS, sigma=10.0)
        intra.backward()
        # Descending the intra gradient moves (0, 3) towards its task's mean (0, 5).
        assert latents.grad[1, 1] < 0
        latents.grad = None
        _, inter = cluster_losses(latents, self.TASK_IDS, sigma=10.0)
        inter.backward()
        # Descending the inter gradient moves task 3's latents away from task 7's mean (1, 0).
        assert latents.grad[3, 1] < 0


class TestImaginedContext:
    """The imagined-context term: encoder-only gradients, targets between the windows' means."""

    def _loss(self, env_class, **weights):
        torch.manual_seed(0)
        encoder = make_context_encoder(
            "gru",
            observation_dim=env_class.state_dim,
            action_dim=env_class.action_dim,
            latent_dim=3,
            hidden_dim=16,
        )
        decoder = make_decoder(env_class, latent_dim=3, hidden_dim=16)
        return ContextVAELoss(encoder, decoder, **weights)

    @pytest.mark.parametrize("env_class", ENV_CLASSES)
    def test_term_trains_the_encoder_only(self, env_class):
        loss = self._loss(env_class, alpha_imagined=2.0, min_context=2)
        data = TestContextVAELoss()._create_mock_data(env_class)
        out = loss(data)
        expected = 2.0 * float(out["imagined_error"])
        assert float(out["loss_imagined"].detach()) == pytest.approx(expected, rel=1e-5)
        out["loss_imagined"].backward()
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in loss.encoder.parameters())
        assert all(p.grad is None for p in loss.decoder.parameters())

    def test_zero_weight_leaves_the_term_out(self):
        out = self._loss(Navigation2DEnv)(TestContextVAELoss()._create_mock_data(Navigation2DEnv))
        assert "loss_imagined" not in out

    @pytest.mark.parametrize("extrapolation", [0.0, 0.25])
    def test_targets_lie_on_lines_through_the_anchors(self, monkeypatch, extrapolation):
        torch.manual_seed(0)
        loss = self._loss(Navigation2DEnv, alpha_imagined=1.0, imagined_extrapolation=extrapolation)
        anchors = torch.tensor([[[0.0, 0.0, 0.0]], [[1.0, 2.0, 3.0]]])  # [2, 1, Z]
        seen = {}

        class Recorder(torch.nn.Module):
            def forward(self, state, action, latent):
                seen["latent"] = latent
                return state, torch.zeros(*state.shape[:-1], 1)

        monkeypatch.setattr(loss, "decoder", Recorder())
        observation = torch.zeros(2, 1, 4, 2)
        lams = []
        for _ in range(200):
            loss.imagined_context_error(observation, torch.zeros(2, 1, 4, 2), anchors)
            target = seen["latent"].reshape(-1, 3)
            # Every target is lambda * (1, 2, 3): lambda in [-(1 + e), 1 + e], either order,
            # and 0 only when both anchors are the same one.
            lam = target[:, 0]
            assert torch.allclose(target, lam[:, None] * torch.tensor([1.0, 2.0, 3.0]))
            lams.append(lam)
        lam = torch.cat(lams).abs()
        assert bool((lam <= 1 + extrapolation).all())
        assert bool((lam > 1).any()) == (extrapolation > 0)  # beyond an anchor only if allowed

    @pytest.mark.parametrize("field", ["alpha_imagined", "imagined_extrapolation"])
    def test_negative_values_are_named(self, field):
        with pytest.raises(ValueError, match=field):
            self._loss(Navigation2DEnv, **{field: -1.0})

    @pytest.mark.parametrize("windows", [None, 2])
    def test_the_term_replays_the_first_windows_of_each_task(self, monkeypatch, windows):
        """k windows: each task's first k, with their own posterior means as anchors."""
        data = TestContextVAELoss()._create_mock_data(Navigation2DEnv, N=3, M=4)
        loss = self._loss(Navigation2DEnv, alpha_imagined=1.0, imagined_windows=windows)
        seen = {}
        original = loss.imagined_context_error

        def spy(observation, action, anchors):
            seen.update(observation=observation, action=action, anchors=anchors)
            return original(observation, action, anchors)

        monkeypatch.setattr(loss, "imagined_context_error", spy)
        out = loss(data)
        k = 4 if windows is None else windows
        assert torch.isfinite(out["imagined_error"])
        torch.testing.assert_close(seen["observation"], data[:, :k][keys.OBSERVATION])
        torch.testing.assert_close(seen["action"], data[:, :k][keys.ACTION])
        with torch.no_grad():
            means = loss.infer(data)[0]  # the whole windows' posteriors: no min_context here
        torch.testing.assert_close(seen["anchors"], means[:, :k])

    @pytest.mark.parametrize("windows", [0, -1, 1.5])
    def test_a_bad_imagined_window_count_is_named(self, windows):
        with pytest.raises(ValueError, match="imagined_windows"):
            self._loss(Navigation2DEnv, imagined_windows=windows)
