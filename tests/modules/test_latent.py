"""The latent providers against hand-computed posteriors, and one z for collection,
relabelling and meta-test."""

from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from metadreamer_rl import keys
from metadreamer_rl.data.exploration import make_exploration_policy
from metadreamer_rl.evaluation import meta_test
from metadreamer_rl.families.cartpole import CartPoleEnv
from metadreamer_rl.families.navigation2d import Navigation2DEnv
from metadreamer_rl.modules import make_context_encoder
from metadreamer_rl.modules.latent import (
    LatentTracker,
    OnlinePosterior,
    OracleLatent,
    episode_latents,
    explored_latents,
    normalised_factors,
)

GOALS = torch.tensor([[1.0, 0.5], [-1.5, 1.5], [0.0, 2.0]])
Z = 3
T = Navigation2DEnv.horizon


@pytest.fixture(autouse=True)
def _seeded():
    torch.manual_seed(0)


def _encoder(kind="gru", env_class=Navigation2DEnv):
    return make_context_encoder(
        kind,
        observation_dim=env_class.state_dim,
        action_dim=env_class.action_dim,
        latent_dim=Z,
        hidden_dim=8,
    )


class _Wander(nn.Module):
    """Acts on the position alone, records the latent it was given."""

    def __init__(self):
        super().__init__()
        self.seen: list[torch.Tensor] = []

    def forward(self, observation, latent):
        self.seen.append(latent.clone())
        x, y = observation.unbind(-1)
        return torch.stack([torch.sin(3 * y + 1), torch.cos(2 * x)], dim=-1)


def _actor():
    policy = _Wander()
    module = TensorDictModule(
        policy, in_keys=[keys.OBSERVATION, keys.LATENT_SAMPLE], out_keys=[keys.ACTION]
    )
    return module, policy


def _by_hand(encoder, rollout, row, upto):
    """The encoder's posterior mean after the first ``upto`` tuples of one row, by one call."""
    with torch.no_grad():
        loc, _ = encoder(
            rollout[keys.OBSERVATION][row, None, :upto],
            rollout[keys.ACTION][row, None, :upto],
            rollout[keys.NEXT, keys.REWARD][row, None, :upto],
            rollout[keys.NEXT, keys.OBSERVATION][row, None, :upto],
        )
    return loc[0, -1]


def test_oracle_latent_is_the_normalised_factors():
    env = TransformedEnv(Navigation2DEnv(GOALS, seed=0), OracleLatent(Navigation2DEnv.family))
    check_env_specs(env)
    rollout = env.rollout(3)
    # x in [-2, 2] -> x / 2, y in [0, 2] -> y - 1, by hand.
    expected = torch.stack([GOALS[:, 0] / 2, GOALS[:, 1] - 1], dim=-1)
    assert torch.allclose(rollout[keys.LATENT_SAMPLE], expected[:, None].expand(3, 3, 2))
    assert torch.allclose(normalised_factors(GOALS, Navigation2DEnv.family), expected)


@pytest.mark.parametrize("kind", ["gru", "mlp"])
def test_online_posterior_transform_is_the_posterior_so_far(kind):
    context_steps = 20
    encoder = _encoder(kind)
    env = TransformedEnv(
        Navigation2DEnv(GOALS, seed=0, init_noise=0.5),
        OnlinePosterior(encoder, context_steps=context_steps),
    )
    check_env_specs(env)
    actor, _ = _actor()
    rollout = env.rollout(T, actor)
    z, next_z = rollout[keys.LATENT_SAMPLE], rollout[(keys.NEXT, *keys.LATENT_SAMPLE)]
    assert torch.equal(z[:, 0], torch.zeros(3, Z))  # the prior mean before any tuple
    for row in range(3):
        for t in (1, 7, context_steps):
            assert torch.allclose(z[row, t], _by_hand(encoder, rollout, row, t), atol=1e-5)
        held = _by_hand(encoder, rollout, row, context_steps)
        assert torch.allclose(z[row, context_steps:], held.expand(T - context_steps, Z), atol=1e-5)
    assert torch.allclose(next_z[:, :-1], z[:, 1:])  # the z of s' is the next step's z


@pytest.mark.parametrize("protocol", ["online", "explore_exploit"])
def test_a_new_episode_starts_as_the_protocol_says(protocol):
    """Across an auto-reset (partial reset at the horizon) in a collector-style rollout."""
    context_steps = 10
    encoder = _encoder()
    env = TransformedEnv(
        Navigation2DEnv(GOALS, seed=0),
        OnlinePosterior(encoder, context_steps=context_steps, protocol=protocol),
    )
    actor, _ = _actor()
    rollout = env.rollout(2 * T, actor, break_when_any_done=False)
    z = rollout[keys.LATENT_SAMPLE]
    first = torch.stack([_by_hand(encoder, rollout[:, :T], r, context_steps) for r in range(3)])
    if protocol == "online":
        second = rollout[:, T:]
        assert torch.equal(z[:, T], torch.zeros(3, Z))
        for row in range(3):
            assert torch.allclose(z[row, T + 5], _by_hand(encoder, second, row, 5), atol=1e-5)
    else:
        assert torch.equal(z[:, :T], torch.zeros(3, T, Z))  # exploring on the prior
        assert torch.allclose(z[:, T:], first[:, None].expand(3, T, Z), atol=1e-5)


def test_a_row_past_its_episodes_end_adds_nothing_to_its_context():
    """In a rollout stopped only once every row is done, done rows keep stepping, unseen."""
    encoder = _encoder(env_class=CartPoleEnv)
    tracker = LatentTracker(encoder, 4, context_steps=CartPoleEnv.horizon)
    transform = OnlinePosterior.following(tracker)
    assert transform.tracker is tracker
    tasks = torch.tensor([[9.8, 10.0], [4.9, 12.0], [19.6, 5.0], [0.98, 15.0]])
    env = TransformedEnv(CartPoleEnv(tasks, seed=0), transform)
    push_right = make_exploration_policy(env.action_spec, "random")  # random pushes: falls
    rollout = env.rollout(CartPoleEnv.horizon, push_right, break_when_all_done=True)
    ends = rollout[keys.NEXT, keys.DONE][..., 0].int().argmax(1) + 1  # each row's length
    assert len(set(ends.tolist())) > 1  # rows end at different steps
    for row in range(4):
        expected = _by_hand(encoder, rollout, row, int(ends[row]))
        torch.testing.assert_close(tracker.latent[row], expected, atol=1e-5, rtol=0)


def test_collection_relabelling_and_meta_test_give_the_same_z():
    """One implementation: the same encoder and transitions give the same z three ways."""
    context_steps = 16
    encoder = _encoder()
    env = TransformedEnv(
        Navigation2DEnv(GOALS, seed=0, init_noise=0.5),
        OnlinePosterior(encoder, context_steps=context_steps),
    )
    actor, _ = _actor()
    collected = env.rollout(T, actor)
    relabelled, relabelled_next = episode_latents(
        encoder, collected.exclude(keys.LATENT), context_steps=context_steps
    )
    assert torch.equal(relabelled, collected[keys.LATENT_SAMPLE])
    assert torch.equal(relabelled_next, collected[(keys.NEXT, *keys.LATENT_SAMPLE)])
    actor, policy = _actor()
    meta_test(
        Navigation2DEnv(GOALS, seed=0, init_noise=0.5),
        encoder,
        actor,
        num_episodes=1,
        context_steps=context_steps,
    )
    assert torch.equal(torch.stack(policy.seen, dim=1), relabelled)


def test_episode_latents_leave_out_invalid_steps():
    encoder = _encoder("gru", CartPoleEnv)
    env = CartPoleEnv(torch.tensor([[9.8, 10.0], [4.9, 12.0]]), seed=0)
    data = env.rollout(30, break_when_any_done=False)
    valid = torch.ones(2, 30, dtype=torch.bool)
    valid[1, 5:] = False
    _, next_z = episode_latents(encoder, data, context_steps=50, valid=valid)
    assert torch.allclose(next_z[1, -1], _by_hand(encoder, data, 1, 5), atol=1e-5)
    assert torch.allclose(next_z[0, -1], _by_hand(encoder, data, 0, 30), atol=1e-5)


def test_explored_latents_are_the_posterior_of_the_exploration_context():
    context_steps = 12
    encoder = _encoder()
    data = Navigation2DEnv(GOALS, seed=0, init_noise=0.5).rollout(T)  # random actions
    z = explored_latents(encoder, data, context_steps=context_steps)
    for row in range(3):
        assert torch.allclose(z[row], _by_hand(encoder, data, row, context_steps), atol=1e-5)
    # A context stops with its episode's first done transition (which it includes).
    cartpole = CartPoleEnv(torch.tensor([[9.8, 10.0], [4.9, 12.0]]), seed=0)
    data = cartpole.rollout(60, break_when_any_done=False)
    encoder = _encoder("gru", CartPoleEnv)
    z = explored_latents(encoder, data, context_steps=50)
    for row in range(2):
        done = data[keys.NEXT, keys.DONE][row].reshape(-1)
        assert bool(done.any())
        upto = min(int(done.nonzero()[0]) + 1, 50)
        assert torch.allclose(z[row], _by_hand(encoder, data, row, upto), atol=1e-5)


def test_random_exploration_at_meta_test_is_seeded_and_ignores_the_actor():
    """The exploration episode is a seeded random-policy episode; z is its posterior."""
    context_steps = 16
    encoder = _encoder()

    def run(actor, seed):
        return meta_test(
            Navigation2DEnv(GOALS, seed=0, init_noise=0.5),
            encoder,
            actor,
            num_episodes=2,
            context_steps=context_steps,
            protocol="explore_exploit",
            exploration="random",
            seed=seed,
        )

    before = torch.random.get_rng_state()
    wander, policy = _actor()
    first = run(wander, seed=3)
    assert torch.equal(torch.random.get_rng_state(), before)  # the global generator is restored
    # Every latent the wandering actor saw is the revealed one: it never acted while exploring.
    assert all(torch.equal(seen, first.latents) for seen in policy.seen)
    still = TensorDictModule(
        lambda observation, latent: torch.zeros_like(observation),
        in_keys=[keys.OBSERVATION, keys.LATENT_SAMPLE],
        out_keys=[keys.ACTION],
    )
    other = run(still, seed=3)
    assert torch.equal(other.returns[:, 0], first.returns[:, 0])
    assert torch.equal(other.latents, first.latents)
    assert not torch.equal(run(wander, seed=4).latents, first.latents)
    # The same exploration episode, recorded by a plain random-policy rollout with the seed.
    env = Navigation2DEnv(GOALS, seed=0, init_noise=0.5)
    torch.manual_seed(3)
    recorded = env.rollout(T, make_exploration_policy(env.action_spec, "random"))
    expected = explored_latents(encoder, recorded, context_steps=context_steps)
    assert torch.equal(first.latents, expected)
    assert torch.allclose(first.returns[:, 0], recorded[keys.NEXT, keys.REWARD].sum((1, 2)))


def test_an_unknown_exploration_is_named():
    actor, _ = _actor()
    with pytest.raises(ValueError, match="exploration must be one of"):
        meta_test(
            Navigation2DEnv(GOALS, seed=0),
            _encoder(),
            actor,
            context_steps=4,
            protocol="explore_exploit",
            exploration="curious",
        )


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"context_steps": 0}, "context_steps must be a positive integer"),
        ({"context_steps": 2.5}, "context_steps must be a positive integer"),
        ({"context_steps": 4, "protocol": "explore"}, "protocol must be one of"),
        ({"context_steps": 4, "posterior": "mode"}, "posterior must be one of"),
    ],
)
def test_bad_tracker_arguments_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        LatentTracker(_encoder(), 3, **kwargs)
    if "posterior" not in kwargs:
        with pytest.raises(ValueError, match=message):
            OnlinePosterior(_encoder(), **kwargs)


def test_stepping_before_a_reset_is_refused():
    env = TransformedEnv(
        Navigation2DEnv(GOALS, seed=0), OnlinePosterior(_encoder(), context_steps=4)
    )
    with pytest.raises(RuntimeError, match="reset the env before stepping"):
        env.transform._step(env.base_env.reset().set(keys.ACTION, torch.zeros(3, 2)), None)
