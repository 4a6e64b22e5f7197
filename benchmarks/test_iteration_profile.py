"""Where a MetaDreamer iteration's time goes, per family: the per-iteration profile.

Each round is one `MetaDreamerTrainer.train_iteration` of the family's policy run (its run
defaults and data variant; pretraining cut to one encoder step, which is not timed), with
the encoder steps beside the SAC updates on a second thread (``concurrent_updates``, the
default) or one after the other. The trainer times its own phases (the ``seconds_*`` metrics
it logs in every run): collection by source (R: real env steps with the policy, IR / I:
decoder rollouts) and the exploration episode, the encoder-decoder steps, labelling the real
batches, the SAC updates and the whole iteration. A learning-curve point's meta-test
(`MetaDreamerTrainer.evaluate` on the held-out interpolation tasks) is timed once a round
too; the run pays it every ``eval_every`` iterations. The report sets the iteration beside its
SAC updates: the target is at most 2x.
"""

from __future__ import annotations

import statistics
import time

import pytest
import torch

from metadreamer_rl.experiments import MetaDreamerRunConfig
from metadreamer_rl.experiments.metadreamer import held_out_splits
from metadreamer_rl.families import get_env_class

# A sibling in benchmarks/: the report's group name.
from report import PROFILE_GROUP

FAMILIES = {  # the data variant each family's policy table leads with
    "navigation2d": "R8I8x",
    "cartpole": "R8I8",
    "highway_merge_v0": "R8I8",
    "walker2d": "R8I8",
}
ROUNDS, WARMUP_ROUNDS = 3, 1


def _trainer(family: str, concurrent: bool):
    config = MetaDreamerRunConfig.for_family(
        family,
        variant=FAMILIES[family],
        loop={"encoder_pretrain_steps": 1, "concurrent_updates": concurrent},
    )
    trainer = config.make_trainer()
    trainer.pretrain()
    return config, trainer


@pytest.mark.parametrize("concurrent", [True, False], ids=["concurrent", "sequential"])
@pytest.mark.parametrize("family", list(FAMILIES))
def test_iteration_profile(benchmark, family: str, concurrent: bool) -> None:
    config, trainer = _trainer(family, concurrent)
    tasks = held_out_splits(get_env_class(family).family, config.seed).interpolation
    phases: list[dict[str, float]] = []

    def iteration() -> None:
        metrics = trainer.train_iteration()
        start = time.perf_counter()
        trainer.evaluate(tasks, seed=config.seed)
        seconds = {k: float(v) for k, v in metrics.items() if k.startswith("seconds_")}
        phases.append({**seconds, "seconds_evaluation": time.perf_counter() - start})

    benchmark.group = PROFILE_GROUP
    torch.manual_seed(0)
    try:
        benchmark.pedantic(iteration, rounds=ROUNDS, warmup_rounds=WARMUP_ROUNDS)
    finally:
        trainer.close()
    timed = phases[WARMUP_ROUNDS:]
    benchmark.extra_info.update(
        family=family,
        variant=FAMILIES[family],
        concurrent=concurrent,
        updates=trainer.config.policy_updates_per_iteration,
        encoder_steps=trainer.config.encoder_steps_per_iteration,
        eval_every=config.eval_every,
        phases={k: statistics.median(p[k] for p in timed) for k in timed[0]},
    )
    assert len(timed) == ROUNDS
    assert all(p["seconds_updates"] > 0 for p in timed)
