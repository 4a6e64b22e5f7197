"""PEARL against its authors' code (oyster) on oyster's point robot, curve beside curve.

oyster is run as it is, from a snapshot of github.com/katerakelly/oyster; nothing of it is
copied into this project. Four subcommands:

* ``setup --mirror GIT_DIR --dir DIR``: extracts oyster's ``rlkit``, ``configs`` and
  ``launch_experiment.py`` from the snapshot (``fetch github:katerakelly/oyster`` gives one),
  keeps only the point robot among its envs (the others import mujoco_py, which its point-robot
  runs never touch) and builds a virtual environment with torch 2.13.0 and oyster's other
  imports (gym, click, python-dateutil, joblib, gtimer).
* ``oyster --dir DIR --name NAME --iterations N [--batch-size B] --out CSV``: runs oyster's
  own ``configs/point-robot.json`` for N iterations, on the CPU, with ``batch_size`` (its RL
  transitions per task and update) set to B, and copies its ``progress.csv`` to CSV (also
  when stopped with Ctrl-C, with the iterations finished).
* ``ours --out CSV --iterations N [--batch-size B] [--seed S]``: this project's `PEARLTrainer`
  on `POINT_ROBOT`'s oyster splits with the family's PEARL defaults, the same three returns
  written after every iteration under oyster's column names.
* ``report --run LABEL=CSV ... --out MD``: every run's plateau beside the oracle's return, then
  every run's curve.

Each run writes its command line beside its CSV (``.command``), which `report` names. The
three returns, in oyster's names: ``AverageReturn_all_test_tasks`` (meta-test on the 20 test
goals, the last of 3 episodes: prior sample first, then the posterior of everything seen),
``AverageReturn_all_train_tasks`` (the same on training goals) and
``AverageTrainReturn_all_train_tasks`` (training goals, z from each task's stored context).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

TEST_RETURN = "AverageReturn_all_test_tasks"
TRAIN_ONLINE_RETURN = "AverageReturn_all_train_tasks"
TRAIN_STORED_RETURN = "AverageTrainReturn_all_train_tasks"
COLUMNS = (TEST_RETURN, TRAIN_ONLINE_RETURN, TRAIN_STORED_RETURN)
OYSTER_PACKAGES = ("torch==2.13.0", "numpy", "gym", "click", "python-dateutil", "joblib", "gtimer")
POINT_ROBOT_ENV_FILES = ("__init__.py", "point_robot.py", "wrappers.py")


def setup(mirror: Path, directory: Path) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    archive = subprocess.run(
        ["git", f"--git-dir={mirror}", "archive", "HEAD", "configs", "rlkit",
         "launch_experiment.py"],
        check=True, capture_output=True,
    ).stdout  # fmt: skip
    subprocess.run(["tar", "-x", "-C", str(directory)], input=archive, check=True)
    envs = directory / "rlkit" / "envs"
    for path in envs.iterdir():
        if path.name not in POINT_ROBOT_ENV_FILES:
            shutil.rmtree(path) if path.is_dir() else path.unlink()
    wrappers = envs / "wrappers.py"
    wrappers.write_text(wrappers.read_text().replace("import mujoco_py", "mujoco_py = None"))
    venv = directory / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    subprocess.run([str(venv / "bin" / "pip"), "install", "-q", *OYSTER_PACKAGES], check=True)


def record_command(out: Path) -> None:
    """Writes the command that makes ``out`` beside it, for `report` to name."""
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".command").write_text("python " + shlex.join(sys.argv) + "\n")


def run_oyster(
    directory: Path, name: str, iterations: int, batch_size: int | None, out: Path
) -> None:
    config = json.loads((directory / "configs" / "point-robot.json").read_text())
    config["algo_params"]["num_iterations"] = iterations
    if batch_size is not None:
        config["algo_params"]["batch_size"] = batch_size
    output = directory / "output" / name
    config["util_params"] = {"use_gpu": False, "base_log_dir": str(output)}
    path = directory / "configs" / f"{name}.json"
    path.write_text(json.dumps(config, indent=2))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    python = directory / "venv" / "bin" / "python"
    try:
        subprocess.run([str(python), "launch_experiment.py", str(path)], cwd=directory, env=env,
                       check=True)  # fmt: skip
    finally:  # a run stopped with Ctrl-C keeps the iterations it finished
        progress = next(output.rglob("progress.csv"), None)
        if progress is not None:
            shutil.copyfile(progress, out)
            record_command(out)
            print(f"wrote {out}")


def run_ours(out: Path, iterations: int, batch_size: int | None, seed: int) -> None:
    import torch

    from metadreamer_rl.algorithms.pearl import PEARLConfig, PEARLTrainer
    from metadreamer_rl.families.point_robot.defaults import RUN_DEFAULTS
    from metadreamer_rl.families.point_robot.task import oyster_splits

    torch.set_num_threads(1)  # as oyster's run above
    overrides = {"iterations": iterations}
    if batch_size is not None:
        overrides["batch_size_per_task"] = batch_size
    config = PEARLConfig(**{**RUN_DEFAULTS["pearl"], **overrides})
    splits = oyster_splits(seed)
    trainer = PEARLTrainer(splits.train, config, seed=seed)
    trainer.pretrain()
    record_command(out)
    with out.open("w", newline="") as file:
        writer = csv.DictWriter(file, ["Epoch", *COLUMNS])
        writer.writeheader()
        while trainer.iteration < iterations:
            trainer.train_iteration()
            test = trainer.evaluate(splits.interpolation, seed=seed).post_adaptation_return
            train = trainer.training_task_metrics(seed=seed)
            row = {"Epoch": trainer.iteration - 1, TEST_RETURN: test,
                   TRAIN_ONLINE_RETURN: train["train_adapted_return"],
                   TRAIN_STORED_RETURN: train["train_stored_return"]}  # fmt: skip
            writer.writerow(row)
            file.flush()
            print(json.dumps(row), flush=True)


def oracle_return(results: Path) -> float:
    """The oracle SAC's final test-goal return in this project's point-robot comparison."""
    seeds = json.loads(results.read_text())["comparison"]["point_robot"]["curves"]
    finals = [
        curve[-1]["interpolation_return"] for curve in seeds["MetaDreamer-oracle_ref"].values()
    ]
    return sum(finals) / len(finals)


def mean_lines(curves: dict[str, list[dict]], pick, oracle: float) -> list[str]:
    """One row per run: the mean of each return over the rows ``pick(rows)`` gives."""
    lines = [
        "| run | iterations | test | train (meta-test) | train (stored z) | test shortfall |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for label, rows in curves.items():
        chosen = pick(rows)
        means = [sum(float(row[c]) for row in chosen) / len(chosen) for c in COLUMNS]
        shortfall = (oracle - means[0]) / abs(oracle)
        cells = " | ".join(f"{m:.2f}" for m in means)
        span = f"{chosen[0]['Epoch']}-{chosen[-1]['Epoch']} of {len(rows)}"
        lines.append(f"| {label} | {span} | {cells} | {shortfall:.0%} |")
    return [*lines, ""]


def summary_lines(curves: dict[str, list[dict]], last: int, oracle: float) -> list[str]:
    """The plateau table and the table over the iterations every run finished."""
    common = min(len(rows) for rows in curves.values())
    return [
        f"The test return's shortfall from the oracle SAC given the goal, {oracle:.2f} (this",
        "project's, from `docs/results.json`: the mean final return of `MetaDreamer-oracle_ref`",
        "in the point-robot comparison), is (oracle - return) / |oracle|; the bar is 20%.",
        "",
        f"Plateau: the mean over each run's last {last} iterations (all, where it ran fewer):",
        "",
        *mean_lines(curves, lambda rows: rows[-last:], oracle),
        f"Early learning: the mean over the {common} iterations that every run finished:",
        "",
        *mean_lines(curves, lambda rows: rows[:common], oracle),
    ]


def report(runs: list[str], out: Path, command: str, last: int, results: Path) -> None:
    curves, made_by = {}, []
    for spec in runs:
        label, _, path = spec.partition("=")
        with open(path) as file:
            curves[label] = list(csv.DictReader(file))
        run_command, *note = Path(path).with_suffix(".command").read_text().strip().splitlines()
        made_by.append(f"- {label}: `{path}`, by `{run_command}`" + "".join(f" {n}" for n in note))
    lines = [
        "# PEARL against oyster on oyster's point robot",
        "",
        f"Generated by `{command}` from these runs (`benchmarks/oyster_reference.py` says what",
        "each subcommand does):",
        "",
        *made_by,
        "",
        "Returns per iteration (oyster's `Epoch`, from 0): meta-test on the 20 test goals (last",
        "of 3 episodes), the same on training goals, and training goals with z from their",
        "stored context.",
        "",
        *summary_lines(curves, last, oracle_return(results)),
    ]
    for label, rows in curves.items():
        lines += [f"## {label}", "", "| iteration | test | train (meta-test) | train (stored z) |",
                  "|---:|---:|---:|---:|"]  # fmt: skip
        lines += [
            f"| {row['Epoch']} | " + " | ".join(f"{float(row[c]):.2f}" for c in COLUMNS) + " |"
            for row in rows
        ]
        lines.append("")
    out.write_text("\n".join(lines))
    print(f"wrote {out}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    p = commands.add_parser("setup")
    p.add_argument("--mirror", type=Path, required=True, help="oyster's git directory")
    p.add_argument("--dir", type=Path, required=True)
    p = commands.add_parser("oyster")
    p.add_argument("--dir", type=Path, required=True)
    p.add_argument("--name", required=True)
    p.add_argument("--iterations", type=int, required=True)
    p.add_argument("--batch-size", type=int)
    p.add_argument("--out", type=Path, required=True, help="where its progress.csv is copied")
    p = commands.add_parser("ours")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--iterations", type=int, required=True)
    p.add_argument("--batch-size", type=int)
    p.add_argument("--seed", type=int, default=0)
    p = commands.add_parser("report")
    p.add_argument("--run", action="append", required=True, help="LABEL=progress.csv")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--last", type=int, default=10, help="iterations averaged for the plateau")
    p.add_argument("--results", type=Path, default=Path("docs/results.json"))
    args = parser.parse_args()
    if args.command == "setup":
        setup(args.mirror, args.dir)
    elif args.command == "oyster":
        run_oyster(args.dir, args.name, args.iterations, args.batch_size, args.out)
    elif args.command == "ours":
        run_ours(args.out, args.iterations, args.batch_size, args.seed)
    else:
        report(args.run, args.out, "python " + shlex.join(sys.argv), args.last, args.results)


if __name__ == "__main__":
    main()
