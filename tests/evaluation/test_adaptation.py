"""The meta-test protocol against plain env loops and offline encoder calls, and on bad input."""

from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn

from metadreamer_rl import keys
from metadreamer_rl.evaluation import AdaptationResult, evaluate_fixed_latents, meta_test
from metadreamer_rl.families.base import MetaEnv
from metadreamer_rl.families.cartpole import CartPoleEnv
from metadreamer_rl.families.navigation2d import Navigation2DEnv
from metadreamer_rl.modules import make_context_encoder
from metadreamer_rl.modules.actor_critic import make_discrete_sac_agent, make_sac_agent

LATENT_DIM = 3
GOALS = torch.tensor([[1.0, 0.5], [-1.5, 1.5], [0.0, 2.0]])
# Gravity and force per task, spanning the family's ranges.
CARTPOLE_TASKS = torch.tensor([[9.8, 10.0], [4.9, 12.0], [19.6, 5.0], [0.98, 15.0]])


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    yield
    torch.set_num_threads(threads)


def _navigation(**kwargs) -> Navigation2DEnv:
    return Navigation2DEnv(GOALS, seed=0, init_noise=0.5, **kwargs)


def _cartpole(**kwargs) -> CartPoleEnv:
    return CartPoleEnv(CARTPOLE_TASKS, seed=0, **kwargs)


def _wander(observation: torch.Tensor) -> torch.Tensor:
    """A Navigation-2D policy of the position only, bounded, different for every row."""
    x, y = observation.unbind(-1)
    return torch.stack([torch.sin(3 * y + 1), torch.cos(2 * x)], dim=-1)


def _push_right(observation: torch.Tensor) -> torch.Tensor:
    """Always push right: the pole falls within a few dozen steps."""
    return torch.tensor([0, 1]).expand(len(observation), 2)


class Recorder(nn.Module):
    """A policy of the observation alone that records the latent it was given at every call."""

    def __init__(self, policy) -> None:
        super().__init__()
        self.policy = policy
        self.latents: list[torch.Tensor] = []

    def forward(self, observation: torch.Tensor, latent: torch.Tensor) -> torch.Tensor:
        self.latents.append(latent.clone())
        return self.policy(observation)


def _recording_actor(policy, latent_key=keys.LATENT_SAMPLE) -> tuple[TensorDictModule, Recorder]:
    recorder = Recorder(policy)
    actor = TensorDictModule(
        recorder, in_keys=[keys.OBSERVATION, latent_key], out_keys=[keys.ACTION]
    )
    return actor, recorder


def _manual_episodes(env: MetaEnv, policy, num_episodes: int) -> list[TensorDictBase]:
    """Whole episodes ``[N, horizon]`` of plain env stepping, done rows included."""
    episodes = []
    for _ in range(num_episodes):
        observation = env.reset()[keys.OBSERVATION]
        steps = []
        for _ in range(env.horizon):
            step = TensorDict(
                {keys.OBSERVATION: observation, keys.ACTION: policy(observation)},
                batch_size=env.batch_size,
            )
            steps.append(env.step(step))
            observation = step[keys.NEXT, keys.OBSERVATION]
        episodes.append(torch.stack(steps, dim=1))
    return episodes


def _until_done(episode: TensorDictBase, row: int) -> TensorDictBase:
    """One row's transitions up to and including its first done step."""
    done = episode[keys.NEXT, keys.DONE][row].squeeze(-1)
    return episode[row, : int(done.nonzero()[0]) + 1]


def _expected_returns(episodes: list[TensorDictBase]) -> torch.Tensor:
    N = episodes[0].shape[0]
    return torch.tensor(
        [
            [float(_until_done(episode, row)[keys.NEXT, keys.REWARD].sum()) for episode in episodes]
            for row in range(N)
        ]
    )


def _offline_posterior(encoder, context: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
    """The encoder's ``loc, scale`` ``[L, Z]`` after each tuple of one window ``[L]``."""
    action = context[keys.ACTION]
    if action.ndim == 1:  # categorical index
        action = nn.functional.one_hot(action, 2)
    with torch.no_grad():
        loc, scale = encoder(
            context[keys.OBSERVATION][None],
            action[None],
            context[keys.NEXT, keys.REWARD][None],
            context[keys.NEXT, keys.OBSERVATION][None],
        )
    return loc[0], scale[0]


def _encoder(kind: str, env_class: type[MetaEnv]):
    return make_context_encoder(
        kind,
        observation_dim=env_class.state_dim,
        action_dim=env_class.action_dim,
        latent_dim=LATENT_DIM,
        hidden_dim=8,
    )


@pytest.mark.parametrize(
    ("make_env", "make_agent", "env_kwargs", "kind"),
    [
        (_navigation, make_sac_agent, {}, "gru"),
        (_cartpole, make_discrete_sac_agent, {}, "mlp"),
        (_cartpole, make_discrete_sac_agent, {"categorical_action_encoding": True}, "attention"),
    ],
    ids=["navigation-sac-gru", "cartpole-onehot-mlp", "cartpole-categorical-attention"],
)
def test_meta_test_shapes_and_summary(make_env, make_agent, env_kwargs, kind):
    env = make_env(**env_kwargs)
    N = env.batch_size[0]
    env.set_tasks(env.factors, task_ids=torch.arange(10, 10 + N))
    actor, _ = make_agent(type(env), latent_dim=LATENT_DIM, hidden_dim=16, env_kwargs=env_kwargs)
    encoder = _encoder(kind, type(env))
    result = meta_test(env, encoder, actor, num_episodes=2, context_steps=16)
    assert isinstance(result, AdaptationResult)
    assert result.returns.shape == (N, 2)
    assert result.returns.dtype == torch.float32
    assert bool(torch.isfinite(result.returns).all())
    assert torch.equal(result.task_ids, torch.arange(10, 10 + N))
    assert result.latents.shape == (N, LATENT_DIM)
    assert torch.equal(result.per_task_final, result.returns[:, -1])
    assert result.post_adaptation_return == pytest.approx(float(result.returns[:, 1].mean()))
    assert result.first_episode_return == pytest.approx(float(result.returns[:, 0].mean()))
    summary = json.loads(json.dumps(result.to_dict()))
    assert torch.allclose(torch.tensor(summary["returns"]), result.returns)
    assert summary["task_ids"] == list(range(10, 10 + N))
    assert summary["post_adaptation_return"] == pytest.approx(result.post_adaptation_return)
    # Deterministic actions on a freshly seeded env repeat exactly; sampled ones run too.
    again = meta_test(make_env(**env_kwargs), encoder, actor, context_steps=16)
    assert torch.equal(again.returns, result.returns)
    sampled = meta_test(
        make_env(**env_kwargs), encoder, actor, context_steps=16, deterministic=False
    )
    assert sampled.returns.shape == (N, 2)


@pytest.mark.parametrize("kind", ["gru", "mlp", "attention"])
def test_online_protocol_is_each_episodes_posterior_then_held(kind):
    """online: z at step t of an episode is the posterior of its first min(t, C) tuples."""
    context_steps, T = 40, Navigation2DEnv.horizon
    encoder = _encoder(kind, Navigation2DEnv)
    actor, recorder = _recording_actor(_wander)
    result = meta_test(_navigation(), encoder, actor, num_episodes=2, context_steps=context_steps)
    episodes = _manual_episodes(_navigation(), _wander, 2)
    assert torch.allclose(result.returns, _expected_returns(episodes), atol=1e-5)

    used = torch.stack(recorder.latents, dim=1)  # [N, 200, Z]: the z of each step, in order
    assert used.shape == (3, 2 * T, LATENT_DIM)
    for e, episode in enumerate(episodes):
        offline = torch.stack([_offline_posterior(encoder, episode[r])[0] for r in range(3)])
        part = used[:, e * T : (e + 1) * T]
        # Each episode starts at the prior mean: its context is its own.
        assert torch.equal(part[:, 0], torch.zeros(3, LATENT_DIM))
        assert torch.allclose(part[:, 1 : context_steps + 1], offline[:, :context_steps], atol=1e-5)
        held = offline[:, context_steps - 1 : context_steps]
        assert torch.allclose(part[:, context_steps:], held.expand_as(part[:, context_steps:]))
    assert torch.allclose(result.latents, held[:, 0], atol=1e-5)
    assert not torch.allclose(used[:, 1], used[:, context_steps])  # the posterior did move


@pytest.mark.parametrize("kind", ["gru", "mlp"])
def test_explore_exploit_acts_on_the_prior_then_on_the_explored_posterior(kind):
    """explore_exploit: episode 1 acts on zeros; later ones on the posterior of its C tuples."""
    context_steps, T = 40, Navigation2DEnv.horizon
    encoder = _encoder(kind, Navigation2DEnv)
    actor, recorder = _recording_actor(_wander)
    result = meta_test(
        _navigation(),
        encoder,
        actor,
        num_episodes=3,
        context_steps=context_steps,
        protocol="explore_exploit",
    )
    episodes = _manual_episodes(_navigation(), _wander, 3)
    assert torch.allclose(result.returns, _expected_returns(episodes), atol=1e-5)
    used = torch.stack(recorder.latents, dim=1)  # [N, 300, Z]
    assert torch.equal(used[:, :T], torch.zeros(3, T, LATENT_DIM))
    explored = torch.stack(
        [_offline_posterior(encoder, episodes[0][r])[0][context_steps - 1] for r in range(3)]
    )
    assert torch.allclose(used[:, T:], explored[:, None].expand_as(used[:, T:]), atol=1e-5)
    assert torch.allclose(result.latents, explored, atol=1e-5)


@pytest.mark.parametrize("kind", ["gru", "mlp"])
@pytest.mark.parametrize("posterior", ["sample", "mean"])
def test_accumulate_acts_on_a_draw_of_the_posterior_of_every_earlier_episode(kind, posterior):
    """accumulate (oyster's): episode k acts on a z drawn at its start from the posterior of
    episodes 0..k-1 (episode 0: the prior), held; "sample" draws anew, "mean" takes the mean."""
    T, N, E = Navigation2DEnv.horizon, len(GOALS), 3
    encoder = _encoder(kind, Navigation2DEnv)
    actor, recorder = _recording_actor(_wander)
    result = meta_test(
        _navigation(),
        encoder,
        actor,
        num_episodes=E,
        context_steps=E * T,
        protocol="accumulate",
        posterior=posterior,
        generator=torch.Generator().manual_seed(5),
    )
    episodes = _manual_episodes(_navigation(), _wander, E)
    assert torch.allclose(result.returns, _expected_returns(episodes), atol=1e-5)
    used = torch.stack(recorder.latents, dim=1)  # [N, E * T, Z]
    generator = torch.Generator().manual_seed(5)
    if posterior == "sample":  # the tracker's per-row noise is drawn first, then one per episode
        torch.randn(N, LATENT_DIM, generator=generator)
    for k in range(E):
        noise = torch.randn(N, LATENT_DIM, generator=generator)
        if posterior == "mean":
            noise = torch.zeros(N, LATENT_DIM)
        expected = noise.clone()  # the prior N(0, I) for the first episode
        for r in range(N):
            if k > 0:
                seen = torch.cat([episodes[j][r] for j in range(k)], dim=0)
                loc, scale = _offline_posterior(encoder, seen)
                expected[r] = loc[-1] + scale[-1] * noise[r]
        held = used[:, k * T : (k + 1) * T]
        assert torch.allclose(held, expected[:, None].expand_as(held), atol=1e-5), k


@pytest.mark.parametrize("kind", ["gru", "mlp"])
@pytest.mark.parametrize("categorical", [False, True], ids=["onehot", "categorical"])
@pytest.mark.parametrize("protocol", ["online", "explore_exploit"])
def test_done_rows_stop_counting(kind, categorical, protocol):
    """On CartPole the pole falls: rewards and transitions after termination are left out."""

    def policy(observation):
        action = _push_right(observation)
        return action.argmax(-1) if categorical else action

    env_kwargs = {"categorical_action_encoding": categorical}
    encoder = _encoder(kind, CartPoleEnv)
    actor, _ = _recording_actor(policy)
    # A context longer than any episode, so a held z is the posterior of every counted tuple.
    result = meta_test(
        _cartpole(**env_kwargs),
        encoder,
        actor,
        num_episodes=2,
        context_steps=500,
        protocol=protocol,
    )
    episodes = _manual_episodes(_cartpole(**env_kwargs), policy, 2)
    lengths = [len(_until_done(ep, row)) for ep in episodes for row in range(4)]
    assert max(lengths) < CartPoleEnv.horizon  # every row terminated early
    assert torch.allclose(result.returns, _expected_returns(episodes), atol=1e-5)
    # Steps until each episode ended, [task, episode]; the last episode's mean is the summary.
    assert torch.equal(result.lengths, torch.tensor(lengths).reshape(2, 4).T)
    assert result.post_adaptation_length == sum(lengths[4:]) / 4
    # online: the last episode's own tuples; explore_exploit: the first (exploring) episode's.
    source = episodes[-1] if protocol == "online" else episodes[0]
    final = torch.stack(
        [_offline_posterior(encoder, _until_done(source, r))[0][-1] for r in range(4)]
    )
    assert torch.allclose(result.latents, final, atol=1e-5)
    fixed = evaluate_fixed_latents(
        _cartpole(**env_kwargs), actor, torch.zeros(4, LATENT_DIM), num_episodes=2
    )
    assert torch.allclose(fixed.returns, result.returns)
    assert torch.equal(fixed.lengths, result.lengths)


def test_fixed_latents_match_a_plain_rollout():
    latents = torch.randn(3, LATENT_DIM)
    actor, recorder = _recording_actor(_wander)
    result = evaluate_fixed_latents(_navigation(), actor, latents, num_episodes=2)
    episodes = _manual_episodes(_navigation(), _wander, 2)
    assert torch.allclose(result.returns, _expected_returns(episodes), atol=1e-5)
    assert torch.equal(result.latents, latents)
    assert len(recorder.latents) == 2 * Navigation2DEnv.horizon
    assert all(torch.equal(z, latents) for z in recorder.latents)


def test_fixed_latents_reach_the_actor_at_its_key():
    key = ("task", "z")
    actor, recorder = _recording_actor(_wander, latent_key=key)
    evaluate_fixed_latents(_navigation(), actor, torch.ones(3, 2), latent_key=key)
    assert torch.equal(recorder.latents[0], torch.ones(3, 2))


def test_sampled_posterior_is_reproducible_and_a_posterior_sample():
    context_steps = 10
    encoder = _encoder("gru", Navigation2DEnv)

    def run(seed):
        actor, recorder = _recording_actor(_wander)
        generator = torch.Generator().manual_seed(seed)
        meta_test(
            _navigation(),
            encoder,
            actor,
            num_episodes=1,
            context_steps=context_steps,
            posterior="sample",
            generator=generator,
        )
        return torch.stack(recorder.latents, dim=1)

    used = run(0)
    assert torch.equal(used, run(0))
    assert not torch.equal(used, run(1))
    assert torch.equal(used[:, 0], torch.zeros(3, LATENT_DIM))  # the prior mean, not a draw
    episodes = _manual_episodes(_navigation(), _wander, 1)
    noise = torch.randn(3, LATENT_DIM, generator=torch.Generator().manual_seed(0))
    for row in range(3):
        loc, scale = _offline_posterior(encoder, episodes[0][row, :context_steps])
        expected = loc + scale * noise[row]
        assert torch.allclose(used[row, 1 : context_steps + 1], expected, atol=1e-5)
        assert torch.allclose(used[row, context_steps + 1 :], expected[-1].expand(89, -1))


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        ({"num_episodes": 0}, "num_episodes must be a positive integer"),
        ({"context_steps": 0}, "context_steps must be a positive integer"),
        ({"context_steps": 2.5}, "context_steps must be a positive integer"),
        ({"posterior": "median"}, "posterior must be one of"),
    ],
)
def test_bad_meta_test_arguments_are_rejected(arguments, message):
    actor, _ = _recording_actor(_wander)
    encoder = _encoder("gru", Navigation2DEnv)
    with pytest.raises(ValueError, match=message):
        meta_test(_navigation(), encoder, actor, **{"context_steps": 4, **arguments})


@pytest.mark.parametrize(
    ("latents", "arguments", "message"),
    [
        (torch.zeros(2, LATENT_DIM), {}, r"latents must be \[N, Z\] with N = 3"),
        (torch.zeros(3), {}, r"latents must be \[N, Z\]"),
        (torch.zeros(3, 2, dtype=torch.int64), {}, "finite floating-point"),
        (torch.full((3, 2), float("nan")), {}, "finite floating-point"),
        (torch.zeros(3, 2), {"num_episodes": 0}, "num_episodes must be a positive integer"),
    ],
    ids=["batch", "rank", "dtype", "nan", "episodes"],
)
def test_bad_fixed_latent_arguments_are_rejected(latents, arguments, message):
    actor, _ = _recording_actor(_wander)
    with pytest.raises(ValueError, match=message):
        evaluate_fixed_latents(_navigation(), actor, latents, **arguments)


def test_encoder_of_another_family_is_rejected():
    actor, _ = _recording_actor(_wander)
    with pytest.raises(ValueError, match=r"encoder widths .* \(2, 2\)"):
        meta_test(_navigation(), _encoder("gru", CartPoleEnv), actor, context_steps=4)


def test_wrong_action_width_of_encoder_is_rejected():
    encoder = make_context_encoder("mlp", observation_dim=4, action_dim=1, latent_dim=LATENT_DIM)
    actor, _ = _recording_actor(_push_right)
    with pytest.raises(ValueError, match=r"encoder widths .* \(4, 2\)"):
        meta_test(_cartpole(), encoder, actor, context_steps=4)


def test_non_meta_env_is_rejected():
    actor, _ = _recording_actor(_wander)
    with pytest.raises(TypeError, match="MetaEnv"):
        evaluate_fixed_latents("navigation2d", actor, torch.zeros(3, 2))
