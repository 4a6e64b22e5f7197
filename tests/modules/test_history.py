"""The recurrent history encoder: its inputs in a rollout, and its embedding of stored sequences."""

from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictSequential
from torchrl.envs import TransformedEnv

from metadreamer_rl import keys
from metadreamer_rl.families import CartPoleEnv, Navigation2DEnv
from metadreamer_rl.modules.actor_critic import make_discrete_sac_agent, make_sac_agent
from metadreamer_rl.modules.history import (
    PREV_ACTION,
    PREV_REWARD,
    embed_sequences,
    history_transforms,
    make_history_encoder,
)

torch.set_num_threads(1)
H = 8
FAMILIES = [
    pytest.param(Navigation2DEnv, make_sac_agent, id="navigation2d"),
    pytest.param(CartPoleEnv, make_discrete_sac_agent, id="cartpole"),  # episodes end early
]


def _rollout(env_class, make_agent, steps=40):
    torch.manual_seed(0)
    base = env_class(env_class.family.sample_uniform(3, seed=0), seed=0)
    action_dim = base.action_spec.shape[-1]
    encoder, gru = make_history_encoder(env_class.state_dim, action_dim, H)
    actor, _ = make_agent(env_class, latent_dim=H, hidden_dim=16)
    env = TransformedEnv(base, history_transforms(gru, action_dim))
    policy = TensorDictSequential(encoder, actor)
    with torch.no_grad():
        rollout = env.rollout(steps, policy, break_when_any_done=False)
    return encoder, rollout


@pytest.mark.parametrize(("env_class", "make_agent"), FAMILIES)
def test_the_inputs_are_the_last_action_and_reward_zero_at_every_start(env_class, make_agent):
    _, rollout = _rollout(env_class, make_agent)
    starts = rollout.get("is_init").squeeze(-1)
    assert bool(starts[:, 0].all())
    previous_action = rollout.get(keys.ACTION).float()[:, :-1]
    previous_reward = rollout.get((keys.NEXT, keys.REWARD))[:, :-1]
    later = ~starts[:, 1:]
    torch.testing.assert_close(rollout.get(PREV_ACTION)[:, 1:][later], previous_action[later])
    torch.testing.assert_close(rollout.get(PREV_REWARD)[:, 1:][later], previous_reward[later])
    assert bool((rollout.get(PREV_ACTION)[starts] == 0).all())
    assert bool((rollout.get(PREV_REWARD)[starts] == 0).all())
    if env_class is CartPoleEnv:  # partial resets happened, and only their rows restarted
        assert int(starts[:, 1:].sum()) > 0


@pytest.mark.parametrize(("env_class", "make_agent"), FAMILIES)
def test_stored_sequences_embed_as_the_rollout_did_and_next_steps_continue(env_class, make_agent):
    encoder, rollout = _rollout(env_class, make_agent)
    acted = rollout.get(keys.LATENT_SAMPLE)
    stored = rollout.exclude(keys.LATENT_SAMPLE, "recurrent_state", (keys.NEXT, "recurrent_state"))
    batch = embed_sequences(encoder, stored)
    torch.testing.assert_close(batch.get(keys.LATENT_SAMPLE), acted)
    following = batch.get((keys.NEXT, keys.LATENT_SAMPLE))
    assert not following.requires_grad
    continuing = ~rollout.get("is_init")[:, 1:].squeeze(-1)  # the next step is the same episode's
    torch.testing.assert_close(following[:, :-1][continuing], acted[:, 1:][continuing])


def test_the_embedding_carries_the_gradient_and_sequences_must_start_at_a_start():
    encoder, rollout = _rollout(Navigation2DEnv, make_sac_agent)
    stored = rollout.exclude(keys.LATENT_SAMPLE, "recurrent_state", (keys.NEXT, "recurrent_state"))
    embedding = embed_sequences(encoder, stored.clone()).get(keys.LATENT_SAMPLE)
    embedding.sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in encoder.parameters())
    with pytest.raises(ValueError, match="episode start"):
        embed_sequences(encoder, stored[:, 5:].clone())
