"""Decoders p(s', r | s, a, z): physics-informed and plain transitions, reward model, keys."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from metadreamer_rl import keys
from metadreamer_rl.families import CartPoleEnv, MetaEnv, Navigation2DEnv
from metadreamer_rl.families.cartpole import CARTPOLE, cartpole_step
from metadreamer_rl.families.cartpole.physics import push_direction
from metadreamer_rl.families.navigation2d.physics import integrate_position
from metadreamer_rl.modules import ContextDecoder, decoder_module, make_decoder
from metadreamer_rl.modules.decoders import (
    MLPTransition,
    PhysicsInformedTransition,
    RewardModel,
)

ENV_CLASSES = [
    pytest.param(Navigation2DEnv, id="navigation2d"),
    pytest.param(CartPoleEnv, id="cartpole"),
]


def _inputs(env_class: type[MetaEnv], batch: tuple[int, ...], Z: int, seed: int = 0):
    """Observation, action and latent ``[*batch, *]`` of the family."""
    g = torch.Generator().manual_seed(seed)
    if env_class is CartPoleEnv:
        observation = 0.2 * torch.randn(*batch, 4, generator=g)
        action = torch.nn.functional.one_hot(torch.randint(2, batch, generator=g), 2)
    else:
        observation = 6 * torch.rand(*batch, 2, generator=g) - 3
        action = 2 * torch.rand(*batch, 2, generator=g) - 1
    return observation, action, 3 * torch.randn(*batch, Z, generator=g)


class TestDecoders:
    def _create_mock_decoder(
        self, env_class: type[MetaEnv], Z: int = 4, physics: bool = True, seed: int = 0
    ) -> ContextDecoder:
        torch.manual_seed(seed)
        return make_decoder(env_class, latent_dim=Z, physics=physics, hidden_dim=16)

    @pytest.mark.parametrize("env_class", ENV_CLASSES)
    @pytest.mark.parametrize("physics", [True, False])
    @pytest.mark.parametrize("batch", [(1,), (7,), (2, 3)], ids=str)
    def test_shapes(self, env_class, physics, batch):
        decoder = self._create_mock_decoder(env_class, physics=physics)
        next_obs, reward = decoder(*_inputs(env_class, batch, 4))
        assert next_obs.shape == (*batch, env_class.state_dim)
        assert reward.shape == (*batch, 1)
        assert torch.isfinite(next_obs).all()
        assert torch.isfinite(reward).all()
        assert isinstance(decoder.reward, RewardModel)
        kind = PhysicsInformedTransition if physics else MLPTransition
        assert isinstance(decoder.transition, kind)

    def test_navigation2d_transition_is_the_known_law(self):
        decoder = self._create_mock_decoder(Navigation2DEnv, Z=4)
        assert decoder.transition.param_net is None
        assert not list(decoder.transition.parameters())
        observation, action, _ = _inputs(Navigation2DEnv, (64,), 4)
        expected = integrate_position(observation, action)
        for seed in range(3):  # whatever the latent
            latent = 10 * torch.randn(64, 4, generator=torch.Generator().manual_seed(seed))
            next_obs = decoder.transition(observation, action, latent)
            assert torch.equal(next_obs, expected)
            assert torch.equal(decoder(observation, action, latent)[0], expected)
        assert decoder.transition.physical_params(latent).shape == (64, 0)

    def test_navigation2d_transition_clips_at_the_wall(self):
        decoder = self._create_mock_decoder(Navigation2DEnv, Z=2)
        observation = torch.tensor([[3.95, -3.95]])
        action = torch.tensor([[1.0, -1.0]])
        next_obs = decoder.transition(observation, action, torch.zeros(1, 2))
        torch.testing.assert_close(next_obs, torch.tensor([[4.0, -4.0]]))

    @pytest.mark.parametrize("batch", [(32,), (4, 5)], ids=str)
    def test_cartpole_transition_is_cartpole_step_with_learned_params(self, batch):
        decoder = self._create_mock_decoder(CartPoleEnv, Z=4)
        observation, action, latent = _inputs(CartPoleEnv, batch, 4)
        params = decoder.transition.physical_params(latent)
        assert params.shape == (*batch, 2)
        assert (params > 0).all()
        expected = cartpole_step(
            observation, push_direction(action), params[..., 0:1], params[..., 1:2]
        )
        torch.testing.assert_close(decoder.transition(observation, action, latent), expected)
        # The latent matters: other latents, other parameters, other next states.
        other = decoder.transition.physical_params(latent + 1)
        assert not torch.allclose(other, params)

    def test_cartpole_params_positive_for_extreme_latents(self):
        decoder = self._create_mock_decoder(CartPoleEnv, Z=4)
        latent = torch.cat([torch.full((1, 4), -1e3), torch.full((1, 4), 1e3)])
        params = decoder.transition.physical_params(latent)
        assert (params >= 0).all()
        assert torch.isfinite(params).all()

    def test_cartpole_param_scale(self):
        decoder = self._create_mock_decoder(CartPoleEnv)
        assert decoder.transition.param_scale.tolist() == pytest.approx([9.8, 10.0])
        # A zero network output is exactly the typical magnitude: softplus(0) / log 2 = 1.
        net = decoder.transition.param_net
        torch.nn.init.zeros_(net[-1].weight)
        torch.nn.init.zeros_(net[-1].bias)
        params = decoder.transition.physical_params(torch.randn(3, 4))
        torch.testing.assert_close(params, torch.tensor([[9.8, 10.0]]).expand(3, 2))

    @pytest.mark.parametrize("env_class", ENV_CLASSES)
    def test_physics_false_gives_mlp_transition(self, env_class):
        decoder = self._create_mock_decoder(env_class, physics=False)
        assert isinstance(decoder.transition, MLPTransition)
        observation, action, latent = _inputs(env_class, (16,), 4)
        next_obs = decoder.transition(observation, action, latent)
        residual = decoder.transition.net(observation, action.float(), latent)
        torch.testing.assert_close(next_obs, observation + residual)
        assert list(decoder.transition.parameters())

    def test_reward_reads_the_predicted_next_state(self):
        decoder = self._create_mock_decoder(CartPoleEnv)
        observation, action, latent = _inputs(CartPoleEnv, (8,), 4)
        next_obs, reward = decoder(observation, action, latent)
        torch.testing.assert_close(reward, decoder.reward(observation, action, next_obs, latent))

    def test_a_family_without_a_physics_prior_gets_the_plain_transition(self):
        class NoPrior(Navigation2DEnv):
            @classmethod
            def physics_prior(cls):
                return None

        # The default (physics=True) works on every family: informed where a prior exists.
        for physics in (True, False):
            decoder = make_decoder(NoPrior, latent_dim=2, physics=physics)
            assert isinstance(decoder.transition, MLPTransition)
        assert not isinstance(make_decoder(Navigation2DEnv, latent_dim=2).transition, MLPTransition)

    @pytest.mark.parametrize("physics", [True, False])
    def test_transition_model_hook(self, physics):
        class WithHook(Navigation2DEnv):
            @classmethod
            def transition_model(cls, latent_dim: int, hidden_dim: int) -> torch.nn.Module:
                return MLPTransition(cls.state_dim, 2 * cls.action_dim, latent_dim, hidden_dim=3)

        decoder = make_decoder(WithHook, latent_dim=2, physics=physics, hidden_dim=16)
        # physics=True takes the family's module whole; physics=False the plain network.
        expected_in = 2 + (4 if physics else 2) + 2
        assert decoder.transition.net[0].in_features == expected_in
        assert decoder.transition.net[0].out_features == (3 if physics else 16)

    @pytest.mark.parametrize("env_class", ENV_CLASSES)
    @pytest.mark.parametrize("latent_key", [None, ("latent", "loc"), "z"], ids=str)
    def test_decoder_module_keys(self, env_class, latent_key):
        decoder = self._create_mock_decoder(env_class)
        kwargs = {} if latent_key is None else {"latent_key": latent_key}
        module = decoder_module(decoder, **kwargs)
        expected_latent_key = keys.LATENT_SAMPLE if latent_key is None else latent_key
        assert module.in_keys == [keys.OBSERVATION, keys.ACTION, expected_latent_key]
        assert module.out_keys == [keys.PREDICTED_NEXT_OBSERVATION, keys.PREDICTED_REWARD]
        observation, action, latent = _inputs(env_class, (3, 5), 4)
        td = TensorDict({keys.OBSERVATION: observation, keys.ACTION: action}, batch_size=[3, 5])
        td.set(expected_latent_key, latent)
        out = module(td)
        next_obs, reward = decoder(observation, action, latent)
        torch.testing.assert_close(out[keys.PREDICTED_NEXT_OBSERVATION], next_obs)
        torch.testing.assert_close(out[keys.PREDICTED_REWARD], reward)


class TestPhysicsHelpsFitting:
    """A briefly trained decoder fits CartPole far better with the physics prior than without."""

    STEPS = 120

    @staticmethod
    def _data(n: int, seed: int):
        g = torch.Generator().manual_seed(seed)
        factors = CARTPOLE.grid([3, 3]).factors  # 9 tasks
        task = torch.randint(len(factors), (n,), generator=g)
        f = factors[task]
        state = (2 * torch.rand(n, 4, generator=g) - 1) * torch.tensor([2.0, 2.0, 0.2, 2.0])
        action = torch.nn.functional.one_hot(torch.randint(2, (n,), generator=g), 2)
        next_state = cartpole_step(state, push_direction(action), f[:, 0:1], f[:, 1:2])
        latent = f / torch.tensor([9.8, 10.0]) - 1  # the true factors, scaled, as the latent
        return state, action, latent, next_state

    def _fit(self, physics: bool) -> float:
        torch.manual_seed(0)
        decoder = make_decoder(CartPoleEnv, latent_dim=2, physics=physics, hidden_dim=32)
        optimizer = torch.optim.Adam(decoder.transition.parameters(), lr=3e-3)
        state, action, latent, next_state = self._data(256, seed=0)
        for _ in range(self.STEPS):
            error = (decoder.transition(state, action, latent) - next_state).square().sum(-1)
            optimizer.zero_grad()
            error.mean().backward()
            optimizer.step()
        state, action, latent, next_state = self._data(1024, seed=1)  # held out
        with torch.no_grad():
            prediction = decoder.transition(state, action, latent)
            return (prediction - next_state).square().sum(-1).mean().item()

    def test_physics_fits_better(self):
        physics_error = self._fit(physics=True)
        mlp_error = self._fit(physics=False)
        # For scale: predicting "no change" costs about 0.14 on these states.
        assert physics_error < 5e-4
        assert physics_error < mlp_error / 3


def test_physics_reward_is_the_goal_distance_with_the_goal_read_from_z():
    from metadreamer_rl.families.navigation2d.physics import GoalDistanceReward, goal_reward

    decoder = make_decoder(Navigation2DEnv, latent_dim=2, physics_reward=True)
    assert isinstance(decoder.reward, GoalDistanceReward)
    with torch.no_grad():  # g(z) = z: the latent is the goal
        decoder.reward.goal.weight.copy_(torch.eye(2))
        decoder.reward.goal.bias.zero_()
    state, action = torch.randn(6, 2), torch.rand(6, 2) * 2 - 1
    goal = torch.tensor([[1.0, 0.5]]).expand(6, 2)
    next_state, reward = decoder(state, action, goal)
    torch.testing.assert_close(reward, goal_reward(next_state, goal), atol=1e-4, rtol=0)
    # At initialisation the goal is the centre of the goal range, whatever z.
    fresh = make_decoder(Navigation2DEnv, latent_dim=2, physics_reward=True)
    torch.testing.assert_close(fresh.reward.goal.bias, torch.tensor([0.0, 1.0]))


def test_a_family_without_a_reward_model_says_so():
    with pytest.raises(ValueError, match="gives no reward model"):
        make_decoder(CartPoleEnv, latent_dim=2, physics_reward=True)
