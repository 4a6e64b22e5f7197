"""The README's main job: MetaDreamer on Navigation-2D, end to end, in minutes on a CPU.

Meta-trains MetaDreamer (variant R8I8x: 8 real goals plus 8 imaginary ones per iteration, the
library's defaults) with a progress bar, meta-tests it on held-out goals (interpolation and
extrapolation tasks; explore-then-exploit: one episode of random actions, then the policy on the
GRU posterior of its first context window, held; the protocol training collects under),
trains the oracle (the same SAC given the true goal) beside it in a second process, on the
second core, prints the returns next to the prior-z and random policies, and writes figures:
the learning curve and the adapted policy's paths to held-out goals. Rerunning resumes (or
reuses) the runs.
Run: ``python -m metadreamer_rl.demo [--out DIR] [--seed N] [--variant NAME] [--no-oracle]``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from metadreamer_rl import keys
from metadreamer_rl.collectors import LatentContext, OnlinePosterior
from metadreamer_rl.experiments.jobs import map_jobs
from metadreamer_rl.experiments.metadreamer import (
    VARIANTS,
    MetaDreamerRunConfig,
    held_out_splits,
    load_trainer,
    run_metadreamer,
)
from metadreamer_rl.experiments.runner import exit_on_interrupt
from metadreamer_rl.families import make_meta_env
from metadreamer_rl.families.navigation2d import NAVIGATION2D
from metadreamer_rl.plotting import plot_navigation_layout, save_figure

ROWS = (
    ("MetaDreamer, after adaptation", "post_adaptation_return"),
    ("MetaDreamer, first episode", "first_episode_return"),
    ("same policy, prior z = 0", "prior_return"),
    ("uniformly random policy", "random_return"),
)


def print_table(metrics: dict, oracle: dict | None = None) -> None:
    """Mean episode return per held-out split, one row per policy."""
    print(f"\n{'return on held-out tasks':32s}{'interpolation':>16s}{'extrapolation':>16s}")
    rows = [(label, metrics, name) for label, name in ROWS]
    if oracle is not None:
        rows.insert(1, ("oracle SAC, given the true goal", oracle, "post_adaptation_return"))
    for label, source, name in rows:
        cells = "".join(
            f"{source[split][name]:16.1f}" for split in ("interpolation", "extrapolation")
        )
        print(f"{label:32s}{cells}")


def adapted_paths(config: MetaDreamerRunConfig, run_dir: Path) -> torch.Tensor:
    """Positions ``[N, T, 2]`` of the adapted policy on the interpolation tasks.

    One meta-test episode with the z of the run's protocol: under the online protocol the
    policy acts on the posterior it updates from the episode's own transitions (the
    `OnlinePosterior` transform, the same z as `meta_test`); under explore-exploit it acts on
    the z `meta_test` reveals after the exploration episode (a `LatentContext`).
    """
    trainer = load_trainer(config, run_dir)
    tasks = held_out_splits(NAVIGATION2D, config.seed).interpolation
    if trainer.config.protocol == "online":
        provider = OnlinePosterior(
            trainer.label_encoder,
            context_steps=trainer.model_config.context_length,
            protocol="online",
        )
    else:
        provider = LatentContext(trainer.evaluate(tasks, seed=config.seed).latents)
    env = TransformedEnv(make_meta_env(tasks, seed=config.seed), provider)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(env.base_env.horizon, trainer.actor)
    start = rollout[keys.OBSERVATION][:, :1]
    return torch.cat([start, rollout[keys.NEXT, keys.OBSERVATION]], dim=1)


def _train(job: tuple[MetaDreamerRunConfig, Path, bool]) -> dict:
    """One run (or its resumption), on one core; ``job`` is (config, run_dir, progress)."""
    config, run_dir, progress = job
    torch.set_num_threads(1)  # small nets: one thread is as fast and leaves a core free
    return run_metadreamer(config, run_dir, progress=progress)


def main(argv: list[str] | None = None) -> None:
    """Runs (or resumes) the demo run, prints the meta-test table and writes the figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("outputs/demo"), help="output folder")
    parser.add_argument("--seed", type=int, default=0, help="seed of tasks and training")
    parser.add_argument("--variant", default="R8I8x", choices=list(VARIANTS), help="data variant")
    parser.add_argument(
        "--no-oracle", action="store_true", help="skip the oracle run (SAC given the true goal)"
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(1)  # this process only rolls the trained policy out
    config = MetaDreamerRunConfig.for_family("navigation2d", variant=args.variant, seed=args.seed)
    run_dir = args.out / config.run_name()
    print(f"MetaDreamer {args.variant} on Navigation-2D (seed {args.seed}); outputs in {run_dir}")
    jobs = [(config, run_dir, True)]
    if not args.no_oracle and args.variant != "oracle":
        oracle_config = MetaDreamerRunConfig.for_family(
            "navigation2d", variant="oracle", seed=args.seed
        )
        print(
            f"the oracle for comparison, SAC given the true goal, trains beside it "
            f"({args.out / oracle_config.run_name()})"
        )
        jobs.append((oracle_config, args.out / oracle_config.run_name(), False))
    # One process per run, one core each: the oracle's run is shorter and overlaps the other.
    results = map_jobs(_train, jobs, workers=len(jobs))
    metrics, oracle = results[0], (results[1] if len(results) > 1 else None)
    print(
        f"\n{metrics['real_frames']:,} real transitions, {metrics['updates']:,} SAC "
        f"updates, {metrics['train_seconds'] / 60:.1f} min of training"
    )
    print_table(metrics, oracle)

    splits = held_out_splits(NAVIGATION2D, args.seed)
    fig = plot_navigation_layout(
        splits,
        adapted_paths(config, run_dir),
        title=f"MetaDreamer {args.variant}: adapted paths to interpolation-test goals",
        trajectory_label="adapted policy (second episode)",
    )
    paths_figure = save_figure(fig, args.out / "navigation2d_adapted_paths.png")
    print(f"\nfigures: {run_dir / 'learning_curve.png'}, {paths_figure}")


if __name__ == "__main__":
    with exit_on_interrupt():
        main()
