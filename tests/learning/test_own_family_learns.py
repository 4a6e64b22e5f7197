"""Learning test: on a family of the user's own, the library's defaults adapt to held-out tasks.

`own_families.SteerGainEnv` is defined in the tests, sets no run defaults and gives no
physics prior or reward model: the encoder must read the steer and the gain from the
transitions. The run is its R8I8x run on library defaults, shortened to 10 iterations (the
3-seed runs of 30 iterations are in docs/results.md). It is tested on the held-out
interpolation tasks against a scripted pursuit that is told each task's steer and gain, the
same pursuit told nothing, and uniformly random actions. The reference is written out here.
"""

from __future__ import annotations

import own_families as own
import pytest
import torch
from torchrl.envs.utils import step_mdp

from metadreamer_rl import keys
from metadreamer_rl.experiments.metadreamer import (
    MetaDreamerRunConfig,
    held_out_splits,
    random_policy_result,
)
from metadreamer_rl.families import make_meta_env

ITERATIONS = 10


def pursuit_return(tasks, *, told: bool) -> float:
    """Mean return of heading straight for the goal, the command turned back by the steer."""
    env = make_meta_env(tasks, seed=0)
    td, total = env.reset(), torch.zeros(len(tasks))
    goal = torch.tensor(own.STEER_GOAL)
    steer, gain = tasks.factors.unbind(-1)
    for _ in range(env.horizon):
        offset = goal - td[keys.OBSERVATION]
        distance = offset.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        command = offset / distance * (distance / 0.1).clamp(max=1.0)  # stop on the goal
        if told:
            cos, sin = steer.cos()[:, None], steer.sin()[:, None]
            x, y = command[:, :1], command[:, 1:]
            command = torch.cat([cos * x + sin * y, -sin * x + cos * y], -1) / gain[:, None]
        td[keys.ACTION] = command.clamp(-1.0, 1.0)
        td = env.step(td)
        total += td[keys.NEXT, keys.REWARD].squeeze(-1)
        td = step_mdp(td)
    return float(total.mean())


@pytest.fixture(scope="module")
def returns():
    with torch.random.fork_rng():
        torch.set_num_threads(1)
        config = MetaDreamerRunConfig.for_family(
            own.STEER_GAIN.name, variant="R8I8x", loop={"iterations": ITERATIONS}
        )
        trainer = config.make_trainer()
        trainer.pretrain()
        while trainer.iteration < ITERATIONS:
            trainer.train_iteration()
        tasks = held_out_splits(own.STEER_GAIN, seed=0).interpolation
        adapted = trainer.evaluate(tasks).post_adaptation_return
        prior = trainer.evaluate_prior(tasks).post_adaptation_return
        random = random_policy_result(tasks, seed=0, device=trainer.device)
    told, blind = pursuit_return(tasks, told=True), pursuit_return(tasks, told=False)
    return adapted, prior, random.post_adaptation_return, told, blind


def test_the_scripted_reference_needs_the_task():
    tasks = own.STEER_GAIN.grid([5, 3])
    assert pursuit_return(tasks, told=True) > pursuit_return(tasks, told=False) + 100


@pytest.mark.slow
def test_adaptation_closes_most_of_the_gap_to_a_told_pursuit(returns):
    adapted, _, random, told, _ = returns
    closed = (adapted - random) / (told - random)
    assert closed > 0.8, f"adapted {adapted:.1f}, random {random:.1f}, told {told:.1f}"


@pytest.mark.slow
def test_adaptation_beats_the_prior_z_policy_and_the_blind_pursuit(returns):
    adapted, prior, _, _, blind = returns
    assert adapted > prior + 50, f"adapted {adapted:.1f}, prior z {prior:.1f}"
    assert adapted > blind + 50, f"adapted {adapted:.1f}, blind pursuit {blind:.1f}"
