"""MDP-imagination env: TorchRL specs, agreement with the decoder, termination, latents, input."""

from __future__ import annotations

import re

import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs.utils import RandomPolicy, check_env_specs, step_mdp

from metadreamer_rl import keys
from metadreamer_rl.data import TaskReplay, collect_transitions
from metadreamer_rl.families import CartPoleEnv, MetaEnv, Navigation2DEnv
from metadreamer_rl.families.cartpole.physics import THETA_THRESHOLD
from metadreamer_rl.imagination import ImaginedMetaEnv, start_observation_pool
from metadreamer_rl.modules import make_decoder

Z = 3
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


def _decoder(env_class: type[MetaEnv], seed: int = 0) -> nn.Module:
    """A random decoder; Navigation-2D's learns its transition so that it is not the identity."""
    torch.manual_seed(seed)
    return make_decoder(
        env_class, latent_dim=Z, physics=env_class is CartPoleEnv, hidden_dim=16
    ).eval()


def _starts(env_class: type[MetaEnv], B: int, P: int | None = None, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    shape = (B, env_class.state_dim) if P is None else (B, P, env_class.state_dim)
    return 0.05 * (2 * torch.rand(shape, generator=g) - 1)


def _env(env_class, B=4, P=None, horizon=None, device="cpu", seed=0, **kwargs):
    latents = torch.randn(B, Z, generator=torch.Generator().manual_seed(seed + 1))
    return ImaginedMetaEnv(
        env_class,
        _decoder(env_class),
        latents,
        _starts(env_class, B, P, seed),
        horizon=horizon,
        device=device,
        seed=seed,
        **kwargs,
    )


def _actions(env_class, T: int, B: int, seed: int = 0) -> torch.Tensor:
    """A fixed action sequence ``[T, B, A]`` valid for the family."""
    g = torch.Generator().manual_seed(seed)
    if env_class is CartPoleEnv:
        return nn.functional.one_hot(torch.randint(2, (T, B), generator=g), 2)
    return 2 * torch.rand(T, B, 2, generator=g) - 1


class _FixedActions(nn.Module):
    """A policy playing a fixed sequence, indexed by the env's step count."""

    def __init__(self, actions: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("actions", actions)

    def forward(self, step_count: torch.Tensor) -> torch.Tensor:
        rows = torch.arange(self.actions.shape[1], device=step_count.device)
        return self.actions[step_count[..., 0], rows]


# ---- TorchRL contract ----------------------------------------------------------------------------
@pytest.mark.parametrize("env_class", FAMILIES)
@pytest.mark.parametrize("B", [1, 5])
@pytest.mark.parametrize("P", [None, 3])
def test_check_env_specs(env_class, B, P):
    check_env_specs(_env(env_class, B=B, P=P, horizon=4))


def test_check_env_specs_categorical_cartpole():
    env = _env(CartPoleEnv, env_kwargs={"categorical_action_encoding": True})
    check_env_specs(env)
    td = env.rollout(5, RandomPolicy(env.action_spec), break_when_any_done=False)
    assert td[keys.ACTION].shape == (4, 5)


@pytest.mark.parametrize("env_class", FAMILIES)
def test_specs_are_the_real_envs(env_class):
    env = _env(env_class, B=3)
    real = env_class(env_class.family.sample_uniform(3, seed=0))
    assert env.action_spec == real.action_spec
    assert env.reward_spec == real.reward_spec
    assert env.full_done_spec == real.full_done_spec
    assert env.observation_spec[keys.OBSERVATION] == real.observation_spec[keys.OBSERVATION]
    assert env.observation_spec[keys.LATENT_SAMPLE].shape == (3, Z)
    assert keys.FACTORS not in env.observation_spec
    assert env.batch_locked


@pytest.mark.parametrize("env_class", FAMILIES)
def test_real_env_policy_runs_unchanged(env_class):
    real = env_class(env_class.family.sample_uniform(4, seed=0))
    policy = RandomPolicy(real.action_spec)
    td = _env(env_class, B=4, horizon=6).rollout(6, policy)
    assert td.shape == (4, 6)


def test_runs_in_a_torchrl_collector():
    env = _env(CartPoleEnv, B=4, horizon=5)
    env.set_latents(env.latents, torch.zeros(4, 4))
    collector = Collector(env, RandomPolicy(env.action_spec), frames_per_batch=40, total_frames=80)
    batches = list(collector)
    collector.shutdown()
    assert [b.shape for b in batches] == [(4, 10), (4, 10)]
    assert all(b[keys.NEXT, keys.TRUNCATED][:, [4, 9]].all() for b in batches)


# ---- agreement with the decoder ------------------------------------------------------------------
@pytest.mark.parametrize("env_class", FAMILIES)
@pytest.mark.parametrize("device", DEVICES)
def test_steps_equal_the_decoder(env_class, device):
    B, T = 5, 6
    env = _env(env_class, B=B, horizon=50, device=device)
    decoder, z, start = env.decoder, env.latents, env.start_observations[:, 0]
    actions = _actions(env_class, T, B).to(device)

    td = env.reset()
    torch.testing.assert_close(td[keys.OBSERVATION], start)
    observation = start
    for t in range(T):
        td = env.step(td.set(keys.ACTION, actions[t]))
        with torch.no_grad():
            observation, reward = decoder(observation, actions[t], z)
        torch.testing.assert_close(td[keys.NEXT, keys.OBSERVATION], observation)
        torch.testing.assert_close(td[keys.NEXT, keys.REWARD], reward)
        td = step_mdp(td)

    # rollout() under a policy module playing the same sequence gives the same trajectory
    policy = TensorDictModule(
        _FixedActions(actions), in_keys=[keys.STEP_COUNT], out_keys=[keys.ACTION]
    )
    rollout = env.rollout(T, policy)
    assert rollout.device == torch.device(device)
    torch.testing.assert_close(rollout[keys.ACTION], actions.transpose(0, 1))
    torch.testing.assert_close(rollout[keys.NEXT, keys.OBSERVATION][:, -1], observation)
    torch.testing.assert_close(rollout[keys.NEXT, keys.REWARD][:, -1], reward)


def test_categorical_actions_are_one_hot_for_the_decoder():
    onehot = _env(CartPoleEnv, B=4)
    index = _env(CartPoleEnv, B=4, env_kwargs={"categorical_action_encoding": True})
    actions = _actions(CartPoleEnv, 1, 4)[0]
    a = onehot.step(onehot.reset().set(keys.ACTION, actions))
    b = index.step(index.reset().set(keys.ACTION, actions.argmax(-1)))
    torch.testing.assert_close(a[keys.NEXT, keys.OBSERVATION], b[keys.NEXT, keys.OBSERVATION])


def test_navigation_observations_stay_in_the_arena():
    env = _env(Navigation2DEnv, B=2, horizon=5)
    env.set_latents(env.latents, torch.full((2, 2), 3.95))
    td = env.step(env.reset().set(keys.ACTION, torch.ones(2, 2)))
    assert td[keys.NEXT, keys.OBSERVATION].max() <= 4.0


# ---- episode ends --------------------------------------------------------------------------------
def test_cartpole_terminates_by_the_family_rule():
    B = 4
    env = _env(CartPoleEnv, B=B, horizon=50)
    starts = torch.zeros(B, 4)
    starts[::2, 2] = 0.9 * THETA_THRESHOLD  # tilted rows: theta' = theta + tau * 2 > threshold
    starts[::2, 3] = 2.0
    env.set_latents(env.latents, starts)
    td = env.rollout(3, RandomPolicy(env.action_spec), break_when_any_done=False)
    terminated = td[keys.NEXT, keys.TERMINATED][..., 0]
    expected = torch.tensor([True, False, True, False])
    assert (terminated[:, 0] == expected).all()
    torch.testing.assert_close(
        terminated[:, 0], CartPoleEnv.is_terminal(td[keys.NEXT, keys.OBSERVATION][:, 0])[..., 0]
    )
    assert (td[keys.NEXT, keys.DONE] == td[keys.NEXT, keys.TERMINATED]).all()
    assert not td[keys.NEXT, keys.TRUNCATED].any()
    # terminated rows restart from their start state; the others carry on
    torch.testing.assert_close(td[keys.OBSERVATION][::2, 1], starts[::2])
    assert (td[keys.STEP_COUNT][1::2, :, 0] == torch.arange(3)).all()
    # and rollout() stops at the first termination, as on a real env
    assert env.rollout(10, RandomPolicy(env.action_spec)).shape == (B, 1)


@pytest.mark.parametrize("env_class", FAMILIES)
def test_truncation_at_horizon(env_class):
    env = _env(env_class, B=3, horizon=3)
    if env_class is CartPoleEnv:  # upright and still: no termination within a few steps
        env.set_latents(env.latents, torch.zeros(3, 4))
    td = env.rollout(7, RandomPolicy(env.action_spec), break_when_any_done=False)
    truncated = td[keys.NEXT, keys.TRUNCATED][..., 0]
    assert (truncated == torch.tensor([0, 0, 1, 0, 0, 1, 0]).bool()).all(-1).all()
    assert (td[keys.NEXT, keys.DONE] == td[keys.NEXT, keys.TRUNCATED]).all()
    assert (td[keys.STEP_COUNT][..., 0] == torch.tensor([0, 1, 2, 0, 1, 2, 0])).all()
    assert env.rollout(10, RandomPolicy(env.action_spec)).shape == (3, 3)


def test_default_horizon_is_the_familys():
    assert _env(Navigation2DEnv).horizon == Navigation2DEnv.horizon


# ---- latents and start states --------------------------------------------------------------------
@pytest.mark.parametrize("env_class", FAMILIES)
def test_latent_is_constant_and_readable(env_class):
    env = _env(env_class, B=4, horizon=4)
    z = env.latents.clone()

    class Meddler(nn.Module):  # a z-conditioned policy that also overwrites the latent it read
        def __init__(self, spec):
            super().__init__()
            self.spec = spec

        def forward(self, observation, latent):
            assert latent.shape == (4, Z)
            return self.spec.rand(), torch.zeros_like(latent)

    policy = TensorDictModule(
        Meddler(env.action_spec),
        in_keys=[keys.OBSERVATION, keys.LATENT_SAMPLE],
        out_keys=[keys.ACTION, keys.LATENT_SAMPLE],
    )
    td = env.rollout(9, policy, break_when_any_done=False)
    expected = z[:, None].expand(4, 9, Z)
    torch.testing.assert_close(td[keys.NEXT, keys.LATENT_SAMPLE], expected)
    torch.testing.assert_close(env.latents, z)
    torch.testing.assert_close(env.reset()[keys.LATENT_SAMPLE], z)


def test_set_latents_changes_the_task():
    env = _env(Navigation2DEnv, B=2)
    new = torch.ones(2, Z)
    env.set_latents(new)
    torch.testing.assert_close(env.rollout(2)[keys.LATENT_SAMPLE][:, 0], new)


def test_partial_reset_resamples_only_reset_rows():
    B, P = 4, 5
    env = _env(Navigation2DEnv, B=B, P=P, horizon=50)
    pools = env.start_observations
    td = env.reset()
    for _ in range(3):
        td = step_mdp(env.step(td.set(keys.ACTION, torch.ones(B, 2))))
    before = td[keys.OBSERVATION].clone()
    mask = torch.tensor([True, False, True, False])[:, None]
    # TorchRL's contract: a partial reset updates the caller's tensordict for the reset rows
    out = env.reset(td.clone().set(keys.RESET, mask))
    after = out[keys.OBSERVATION]
    torch.testing.assert_close(after[~mask[:, 0]], before[~mask[:, 0]])
    assert (out[keys.STEP_COUNT][:, 0] == torch.tensor([0, 3, 0, 3])).all()
    for row in (0, 2):  # a fresh state of the row's own pool
        assert (after[row] == pools[row]).all(-1).any()


def test_a_step_depends_only_on_its_input():
    """Stateless: stepping one state twice, or a state of another episode, needs no env state."""
    B = 3
    env = _env(Navigation2DEnv, B=B, P=4, horizon=50)
    start = env.reset()
    later = start
    for _ in range(4):
        later = step_mdp(env.step(later.set(keys.ACTION, torch.ones(B, 2))))
    action = torch.full((B, 2), -0.5)
    first = env.step(start.clone().set(keys.ACTION, action))
    env.step(later.clone().set(keys.ACTION, action))  # another state in between
    again = env.step(start.clone().set(keys.ACTION, action))
    torch.testing.assert_close(first[keys.NEXT], again[keys.NEXT])
    with torch.no_grad():
        expected, _ = env.decoder(start[keys.OBSERVATION], action, env.latents)
    torch.testing.assert_close(first[keys.NEXT, keys.OBSERVATION], expected)
    assert (first[keys.NEXT, keys.STEP_COUNT] == 1).all()


@pytest.mark.parametrize("missing", [keys.OBSERVATION, keys.STEP_COUNT])
def test_a_step_without_its_state_names_the_missing_key(missing):
    env = _env(Navigation2DEnv, B=2)
    td = env.reset().set(keys.ACTION, torch.ones(2, 2))
    with pytest.raises(KeyError, match=re.escape(f"stateless: a step reads {missing!r}")):
        env.step(td.exclude(missing))


def test_start_draws_come_from_each_rows_pool_and_follow_the_seed():
    B, P = 6, 4
    pools = torch.arange(B * P * 2, dtype=torch.float32).reshape(B, P, 2) / 100
    decoder = _decoder(Navigation2DEnv)

    def draws(seed):
        env = ImaginedMetaEnv(Navigation2DEnv, decoder, torch.zeros(B, Z), pools, seed=seed)
        return torch.stack([env.reset()[keys.OBSERVATION] for _ in range(8)])  # [8, B, 2]

    a = draws(0)
    member = (a[:, :, None, :] == pools[None]).all(-1)  # [8, B, P]
    assert member.any(-1).all()
    assert member.sum(-1).eq(1).all()
    torch.testing.assert_close(a, draws(0))
    assert not torch.equal(a, draws(1))


def test_start_observation_pool_from_rollout_and_replay():
    tasks = Navigation2DEnv.family.sample_uniform(3, seed=0)
    data = collect_transitions(tasks, rollouts_per_task=1, steps=10, seed=0)
    pool = start_observation_pool(data)
    torch.testing.assert_close(pool, data[keys.OBSERVATION])
    drawn = start_observation_pool(data, num_per_row=4, generator=torch.Generator().manual_seed(0))
    assert drawn.shape == (3, 4, 2)
    assert (drawn[:, :, None] == pool[:, None]).all(-1).any(-1).all()

    replay = TaskReplay(capacity_per_task=100, context_length=5)
    replay.extend(data)
    pool = start_observation_pool(replay, task_ids=[2, 0], windows_per_task=2)
    assert pool.shape == (2, 10, 2)
    own = data[keys.OBSERVATION][[2, 0]]
    assert (pool[:, :, None] == own[:, None]).all(-1).any(-1).all()
    env = ImaginedMetaEnv(Navigation2DEnv, _decoder(Navigation2DEnv), torch.zeros(2, Z), pool)
    assert env.rollout(3).shape == (2, 3)


# ---- bad input -----------------------------------------------------------------------------------
def test_bad_shapes_raise_clear_errors():
    decoder = _decoder(Navigation2DEnv)
    z, starts = torch.zeros(3, Z), torch.zeros(3, 2)
    with pytest.raises(ValueError, match=r"latents must be a non-empty tensor \[N, Z\]"):
        ImaginedMetaEnv(Navigation2DEnv, decoder, torch.zeros(Z), starts)
    with pytest.raises(ValueError, match=r"start_observations must be \[3, 2\]"):
        ImaginedMetaEnv(Navigation2DEnv, decoder, z, torch.zeros(3, 4))
    with pytest.raises(ValueError, match=r"start_observations must be \[3, 2\]"):
        ImaginedMetaEnv(Navigation2DEnv, decoder, z, torch.zeros(2, 2))
    with pytest.raises(ValueError, match=r"\[B, S\] or \[B, P, S\]"):
        ImaginedMetaEnv(Navigation2DEnv, decoder, z, torch.zeros(3, 1, 1, 2))
    with pytest.raises(ValueError, match="non-finite"):
        ImaginedMetaEnv(Navigation2DEnv, decoder, torch.full((3, Z), float("nan")), starts)
    with pytest.raises(ValueError, match="non-finite"):
        ImaginedMetaEnv(Navigation2DEnv, decoder, z, torch.full((3, 2), float("inf")))
    with pytest.raises(ValueError, match="horizon must be a positive integer"):
        ImaginedMetaEnv(Navigation2DEnv, decoder, z, starts, horizon=0)
    with pytest.raises(TypeError, match="MetaEnv subclass"):
        ImaginedMetaEnv(object, decoder, z, starts)

    env = ImaginedMetaEnv(Navigation2DEnv, decoder, z, starts)
    with pytest.raises(ValueError, match=r"latents of shape \(3, 3\)"):
        env.set_latents(torch.zeros(4, Z))
    with pytest.raises(ValueError, match=r"latents of shape \(3, 3\)"):
        env.set_latents(torch.zeros(3, Z + 1))
    with pytest.raises(ValueError, match=r"start_observations must be"):
        env.set_latents(z, torch.zeros(3, 3))
    with pytest.raises(ValueError, match=r"action must have shape \(3, 2\)"):
        env.step(env.reset().set(keys.ACTION, torch.zeros(3, 3)))

    wrong_latent = ImaginedMetaEnv(Navigation2DEnv, decoder, torch.zeros(3, Z + 2), starts)
    with pytest.raises(RuntimeError):  # the decoder itself rejects a latent of the wrong size
        wrong_latent.rollout(2)
