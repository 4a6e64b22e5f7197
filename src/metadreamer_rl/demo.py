"""The README's main job, for now: what the foundation can do, end to end, in seconds.

Samples meta-train and meta-test tasks of each family, steps them batched under a random
policy, prints the factors and returns, and saves a figure of the Navigation-2D layout.
Run: ``python -m metadreamer_rl.demo [--out DIR] [--seed N]``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from metadreamer_rl import keys
from metadreamer_rl.families import make_meta_env
from metadreamer_rl.families.cartpole import CARTPOLE
from metadreamer_rl.families.navigation2d import NAVIGATION2D
from metadreamer_rl.plotting import plot_navigation_layout, save_figure
from metadreamer_rl.tasks import TaskSet, make_splits

TRAIN_GRIDS = {NAVIGATION2D.name: [4, 2], CARTPOLE.name: [4, 2]}


def random_returns(tasks: TaskSet, *, seed: int) -> tuple[torch.Tensor, torch.Tensor, float]:
    """Undiscounted random-policy return per task (one episode each), positions, steps/s."""
    env = make_meta_env(tasks, seed=seed)
    torch.manual_seed(seed)
    start = time.perf_counter()
    rollout = env.rollout(env.horizon, break_when_any_done=False)  # random actions
    elapsed = time.perf_counter() - start
    # Count each task's reward up to (and including) its first episode end.
    done = rollout[keys.NEXT, keys.DONE].squeeze(-1)  # [B, T]
    first_episode = (done.cumsum(-1) - done.long()) == 0
    reward = rollout[keys.NEXT, keys.REWARD].squeeze(-1)
    returns = (reward * first_episode).sum(-1)
    positions = rollout[keys.NEXT, keys.OBSERVATION]
    return returns, positions, rollout.numel() / elapsed


def main(argv: list[str] | None = None) -> None:
    """Runs the demo and prints where its figure went."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("outputs/demo"), help="figure folder")
    parser.add_argument("--seed", type=int, default=0, help="seed of tasks and policy")
    args = parser.parse_args(argv)

    for family in (NAVIGATION2D, CARTPOLE):
        splits = make_splits(family, train_grid=TRAIN_GRIDS[family.name], seed=args.seed)
        print(f"\n=== {family.name}: factors {', '.join(family.factor_names)} ===")
        for split_name in ("train", "interpolation", "extrapolation"):
            tasks = getattr(splits, split_name)[:8]
            returns, positions, speed = random_returns(tasks, seed=args.seed)
            print(f"\n-- {split_name} tasks (random policy, {speed:,.0f} transitions/s) --")
            table = tasks.table().splitlines()
            print(f"{table[0]}  random return")
            for line, ret in zip(table[1:], returns.tolist(), strict=True):
                print(f"{line}  {ret:13.2f}")
            if family is NAVIGATION2D and split_name == "train":
                nav_splits, nav_paths = splits, positions
    fig = plot_navigation_layout(
        nav_splits, nav_paths, title="Navigation-2D: task splits and random-policy trajectories"
    )
    path = save_figure(fig, args.out / "navigation2d_layout.png")
    print(f"\nfigure: {path}")


if __name__ == "__main__":
    main()
