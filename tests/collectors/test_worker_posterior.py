"""The online posterior for real envs in worker processes: `PolicyPosterior` and `LastTransition`.

The reference is the in-process path: each worker's slice collected here by TorchRL's
`Collector` on the same seeded env wrapped in `OnlinePosterior`.
"""

from __future__ import annotations

import copy
from functools import partial

import pytest
import torch
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.envs import InitTracker, TransformedEnv
from torchrl.envs.utils import ExplorationType, check_env_specs

from metadreamer_rl import keys
from metadreamer_rl.collectors import (
    LastTransition,
    MixedSourceCollector,
    OnlinePosterior,
    PolicyPosterior,
)
from metadreamer_rl.data.collection import seeded_worker_env, split_tasks
from metadreamer_rl.families import Navigation2DEnv
from metadreamer_rl.modules import make_context_encoder
from metadreamer_rl.modules.actor_critic import make_sac_agent

torch.set_num_threads(1)

Z, N, CONTEXT = 3, 4, 6
STEPS = Navigation2DEnv.horizon + 10  # each batch crosses an episode end
NEXT_LATENT = (keys.NEXT, *keys.LATENT_SAMPLE)
TASKS = Navigation2DEnv.family.sample_uniform(N, seed=5)


def _factories() -> list:
    return [
        partial(seeded_worker_env, part, 1, i, "cpu")
        for i, part in enumerate(split_tasks(TASKS, 2))
    ]


def _perturb(module: torch.nn.Module) -> None:
    """A trainer's update, which the workers must act on from their next batch."""
    with torch.no_grad():
        for param in module.parameters():
            param.mul_(1.5)


def _agent():
    torch.manual_seed(0)
    actor, _ = make_sac_agent(Navigation2DEnv, latent_dim=Z, hidden_dim=8)
    encoder = make_context_encoder("gru", observation_dim=2, action_dim=2, latent_dim=Z)
    return actor, encoder


@pytest.fixture(scope="module")
def runs():
    """Three batches from two workers and from this process: a new round, then new weights."""
    actor, encoder = _agent()
    initial_encoder = copy.deepcopy(encoder)
    provider = PolicyPosterior(encoder, context_steps=CONTEXT)
    collector = MixedSourceCollector(
        actor,
        _factories(),
        torch.zeros(N, Z),
        real_latent_provider=provider,
        frames_per_batch=N * STEPS,
        exploration_type=ExplorationType.DETERMINISTIC,
    )
    try:
        workers = [collector.next()["R"]]
        provider.start_task()
        collector.reset()  # as set_latents does for each round
        workers.append(collector.next()["R"])
        _perturb(encoder)
        workers.append(collector.next()["R"])
        provider.start_task()  # a new round without a reset: mid-episode
        after_round = collector.next()["R"]
    finally:
        collector.shutdown()

    here = [[], [], []]
    for factory in _factories():
        encoder = copy.deepcopy(initial_encoder)
        transform = OnlinePosterior(encoder, context_steps=CONTEXT)
        local = Collector(
            factory().append_transform(transform),
            actor,
            frames_per_batch=factory().batch_size[0] * STEPS,
            total_frames=-1,
            exploration_type=ExplorationType.DETERMINISTIC,
            auto_register_policy_transforms=False,
        )
        here[0].append(local.next())
        transform.start_task()
        local.reset()
        here[1].append(local.next())
        _perturb(encoder)
        here[2].append(local.next())
        local.shutdown()
    return workers, [torch.cat(parts) for parts in here], after_round


def test_workers_act_on_the_latents_of_the_in_process_posterior(runs):
    workers, here, _ = runs
    for batch, (worker, local) in enumerate(zip(workers, here, strict=True)):
        assert worker.shape == (N, STEPS)
        assert bool((worker[keys.IS_INIT][:, 1:].sum(1) == 1).all())  # an episode ended in it
        for key in (keys.OBSERVATION, keys.ACTION, keys.LATENT_SAMPLE, NEXT_LATENT):
            torch.testing.assert_close(worker[key], local[key], msg=f"batch {batch}: {key}")


def test_the_latents_move_within_the_context_and_are_held_after_it(runs):
    workers, *_ = runs
    z = workers[0][keys.LATENT_SAMPLE]  # one episode from step 0, the next from the horizon
    assert bool((z[:, 0] == 0).all())  # the prior at the first step
    assert not torch.allclose(z[:, 1], z[:, 0])
    held = z[:, CONTEXT : Navigation2DEnv.horizon]
    torch.testing.assert_close(held, held[:, :1].expand_as(held))
    assert bool((z[:, Navigation2DEnv.horizon] == 0).all())  # a new episode, a fresh context


def test_a_new_round_forgets_the_contexts_from_the_next_step(runs):
    *_, after_round = runs
    z = after_round[keys.LATENT_SAMPLE]
    assert not bool(after_round[keys.IS_INIT][:, 0].any())  # mid-episode: no reset
    assert bool((z[:, 0] == 0).all())


def test_worker_batches_leave_out_the_carried_transition(runs):
    workers, *_ = runs
    assert keys.LAST_TRANSITION not in workers[0]
    assert keys.LAST_TRANSITION not in workers[0][keys.NEXT]


def test_last_transition_is_the_step_before_even_across_a_reset():
    env = TransformedEnv(Navigation2DEnv(TASKS[:2], seed=0), LastTransition())
    data = env.rollout(Navigation2DEnv.horizon + 3, break_when_any_done=False)
    first = data[keys.LAST_TRANSITION]
    assert not bool(first["valid"][:, 0].any())
    carried = data[(keys.NEXT, keys.LAST_TRANSITION)]
    assert bool(carried["valid"].all())
    torch.testing.assert_close(carried[keys.OBSERVATION], data[keys.OBSERVATION])
    torch.testing.assert_close(carried[keys.ACTION], data[keys.ACTION])
    torch.testing.assert_close(carried[keys.REWARD], data[(keys.NEXT, keys.REWARD)])
    torch.testing.assert_close(carried["next_observation"], data[(keys.NEXT, keys.OBSERVATION)])
    # What the next step's input carries is that step's transition, the final one included.
    assert bool(first["valid"][:, 1:].all())
    torch.testing.assert_close(first[:, 1:], carried[:, :-1])
    check_env_specs(env)


def test_a_collector_reset_starts_from_the_reset_state():
    """The carried transition copies its tensors: aliases of the step's would take the reset's."""
    env = Navigation2DEnv(TASKS[:2], seed=0).append_transform(LastTransition())
    collector = Collector(env, None, frames_per_batch=2 * 20, total_frames=-1)
    collector.next()
    collector.reset()
    after = collector.next()
    collector.shutdown()
    torch.testing.assert_close(after[keys.OBSERVATION][:, 0], env.reset()[keys.OBSERVATION])
    assert not bool(after[keys.OBSERVATION][:, 0].any())  # Navigation-2D starts at the origin


@pytest.mark.parametrize("protocol", ["online", "explore_exploit"])
def test_on_the_policy_side_it_acts_as_the_env_transform(protocol):
    """In one process: `PolicyPosterior` before the actor against `OnlinePosterior` on the env."""
    actor, encoder = _agent()
    tasks, steps = TASKS[:2], 2 * Navigation2DEnv.horizon + 5  # a revealed z, for PEARL's
    # A context longer than an episode: the z revealed after it holds its final transition.
    context = Navigation2DEnv.horizon + 5
    provider = PolicyPosterior(encoder, context_steps=context, protocol=protocol)
    transform = OnlinePosterior(encoder, context_steps=context, protocol=protocol)
    policy_side = Navigation2DEnv(tasks, seed=0).append_transform(InitTracker())
    policy_side.append_transform(LastTransition())
    batches = {}
    for name, env, policy in (
        ("policy side", policy_side, TensorDictSequential(provider, actor)),
        ("env", Navigation2DEnv(tasks, seed=0).append_transform(transform), actor),
    ):
        collector = Collector(
            env,
            policy,
            frames_per_batch=len(tasks) * steps,
            total_frames=-1,
            exploration_type=ExplorationType.DETERMINISTIC,
            auto_register_policy_transforms=False,
        )
        batches[name] = collector.next()
        collector.shutdown()
    ours, theirs = batches["policy side"], batches["env"]
    torch.testing.assert_close(ours[keys.ACTION], theirs[keys.ACTION])
    torch.testing.assert_close(ours[keys.LATENT_SAMPLE], theirs[keys.LATENT_SAMPLE])
    revealed = theirs[keys.LATENT_SAMPLE][:, Navigation2DEnv.horizon + 1]
    assert protocol == "online" or not bool((revealed == 0).all())


def test_policy_posterior_names_what_its_input_lacks():
    _, encoder = _agent()
    provider = PolicyPosterior(encoder, context_steps=CONTEXT)
    env = Navigation2DEnv(TASKS[:2], seed=0)
    with pytest.raises(KeyError, match="with_last_transition"):
        provider(env.reset())
    with pytest.raises(ValueError, match="context_steps"):
        PolicyPosterior(encoder, context_steps=0)
