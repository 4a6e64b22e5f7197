"""The report command's arguments, and the run -> merge -> write sequence of each subcommand."""

from __future__ import annotations

import argparse
import json
import sys

from metadreamer_rl.config import count_rule
from metadreamer_rl.experiments import METADREAMER_VARIANTS
from metadreamer_rl.experiments.comparison import (
    DEFAULT_METHODS,
    REFERENCE,
    comparison_reference,
    method_names,
    parse_overrides,
    run_comparison,
)
from metadreamer_rl.experiments.jobs import ENGINES, check_engine
from metadreamer_rl.families.highway_merge.outcomes import outcome_tables
from metadreamer_rl.registry import import_family_modules
from metadreamer_rl.reports import store
from metadreamer_rl.reports.comparison import write_comparison_figures
from metadreamer_rl.reports.policy import run_policy, write_policy_figures
from metadreamer_rl.reports.render import render_markdown
from metadreamer_rl.reports.table1 import run_table1

__all__ = ["main", "parser"]


def parser() -> argparse.ArgumentParser:
    """The ``table1``, ``policy``, ``compare`` and ``outcomes`` subcommands."""
    parser = argparse.ArgumentParser(
        prog="python -m metadreamer_rl.reports",
        description="Runs the paper's tables and writes docs/results.md and docs/results.json.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    table1 = sub.add_parser("table1", help="encoder-decoder metrics (Table 1) and ablations")
    table1.add_argument("--families", nargs="+", default=["navigation2d", "cartpole"])
    table1.add_argument("--seeds", type=_positive_int, default=3)
    table1.add_argument("--no-ablations", dest="ablations", action="store_false")
    table1.add_argument("--steps", type=_positive_int, default=None, help="override num_steps")
    table1.add_argument(
        "--jobs", type=_positive_int, default=2, help="runs in parallel (one per core)"
    )
    _engine_arguments(table1)
    table1.add_argument("--runs", default="runs/report", help="folder of the run directories")
    policy = sub.add_parser("policy", help="MetaDreamer's meta-policy per data variant")
    policy.add_argument("--families", nargs="+", default=["navigation2d", "cartpole"])
    policy.add_argument("--seeds", type=_positive_int, default=3)
    policy.add_argument(
        "--variants",
        nargs="+",
        choices=list(METADREAMER_VARIANTS),
        default=None,
        help="variants of every family (default: POLICY_VARIANTS of each)",
    )
    policy.add_argument(
        "--jobs", type=_positive_int, default=2, help="runs in parallel (one per core)"
    )
    _engine_arguments(policy)
    policy.add_argument(
        "--runs", default="runs/report", help="folder of the run directories (under policy/)"
    )
    compare = sub.add_parser("compare", help="data efficiency of MetaDreamer, PEARL and MAML")
    compare.add_argument("--families", nargs="+", default=["navigation2d", "cartpole"])
    compare.add_argument("--seeds", type=_positive_int, default=3)
    compare.add_argument(
        "--methods",
        nargs="+",
        choices=method_names(),
        default=list(DEFAULT_METHODS),
        metavar="METHOD",
        help=f"methods, {{Method}}-{{variant}}: {', '.join(method_names())}",
    )
    compare.add_argument(
        "--fractions",
        type=float,
        nargs="+",
        default=[0.8],
        help="threshold fractions, one table each (the first is the main one)",
    )
    compare.add_argument(
        "--reference",
        metavar="METHOD",
        help=f"the method ratios are relative to (default: {REFERENCE} if among the methods, "
        "else the first method)",
    )
    compare.add_argument(
        "--jobs", type=_positive_int, default=2, help="runs in parallel (one per core)"
    )
    _engine_arguments(compare)
    compare.add_argument(
        "--runs", default="runs/report", help="folder of the run directories (policy/, baselines/)"
    )
    compare.add_argument(
        "--set",
        dest="overrides",
        nargs="+",
        default=[],
        metavar="METHOD.FIELD=VALUE",
        help="run-config fields of one method's runs, e.g. pearl.algo.iterations=256",
    )
    outcomes = sub.add_parser("outcomes", help="Highway-Merging: scripted merges per factor value")
    outcomes.add_argument("--families", nargs="+", default=["highway_merge_v0", "highway_merge_v1"])
    outcomes.add_argument(
        "--starts", type=_positive_int, default=512, help="start states per table row"
    )
    outcomes.add_argument(
        "--information-starts",
        type=_positive_int,
        default=64,
        help="start states per task of the value-of-information grid",
    )
    for subcommand in (table1, policy, compare):
        subcommand.add_argument(
            "--family-module",
            dest="family_modules",
            action="append",
            default=[],
            metavar="MODULE",
            help="a module name or .py file that registers families of your own "
            "(register_family), imported here and in every run's process; repeatable",
        )
    for subcommand in (table1, policy, compare, outcomes):
        subcommand.add_argument(
            "--out",
            default=str(store.DOCS),
            help="folder of results.md, results.json and figures/, kept across commands "
            "(default: docs)",
        )
    return parser


def _positive_int(text: str) -> int:
    """An argparse type; argparse names the option ("argument --seeds: must be ...")."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be {count_rule()}, got {text!r}")
    return value


def _engine_arguments(subcommand: argparse.ArgumentParser) -> None:
    subcommand.add_argument(
        "--engine",
        choices=list(ENGINES),
        default="process",
        help="where the runs execute: a local process pool (default) or Ray",
    )
    subcommand.add_argument(
        "--ray-address",
        default=None,
        help="a running Ray cluster's address (with --engine ray; default: a local Ray)",
    )


def main(argv: list[str] | None = None) -> None:
    """Entry point of ``python -m metadreamer_rl.reports``."""
    command_parser = parser()
    args = command_parser.parse_args(argv)
    try:  # before any run starts
        if args.command != "outcomes":
            import_family_modules(args.family_modules)
            check_engine(args.engine, args.ray_address)
        if args.command == "compare":
            args.overrides = parse_overrides(args.overrides)
            args.reference = comparison_reference(args.methods, args.reference)
    except (ValueError, ImportError) as error:
        command_parser.error(str(error))
    command = f"{store.COMMAND_PREFIX} " + " ".join(argv if argv is not None else sys.argv[1:])
    with store.output_dir(args.out):
        _run_and_write(command_parser, args, command)


def _run_and_write(command_parser: argparse.ArgumentParser, args, command: str) -> None:
    """Runs the subcommand's runs, merges their results into the store and writes it."""
    records, configs, curves, ran, families = [], {}, {}, set(), list(args.families)
    tables, comparison = {}, {}
    if args.command == "table1":
        records, configs = run_table1(args)
        ran_tables, ran_families = {r["table"] for r in records}, {r["family"] for r in records}
        ran = {(table, family, None) for table in ran_tables for family in ran_families}
    elif args.command == "policy":
        records, configs, curves = run_policy(args)
        ran = {store.replace_key(r) for r in records}
        families = sorted({r["family"] for r in records})
    elif args.command == "outcomes":
        tables = outcome_tables(
            args.families,
            starts=args.starts,
            information_starts=args.information_starts,
            progress=True,
        )
    else:
        comparison = run_comparison(
            args.families,
            methods=args.methods,
            seeds=range(args.seeds),
            runs_dir=args.runs,
            jobs=args.jobs,
            fractions=args.fractions,
            reference=args.reference,
            overrides=args.overrides,
            engine=args.engine,
            address=args.ray_address,
        )
        configs = {k: v for result in comparison.values() for k, v in result["configs"].items()}

    if not (records or tables or comparison):
        command_parser.exit(
            2, f"{args.command} produced no results; {store.DOCS} was left as it was\n"
        )
    results = store.load_results()  # after the runs, which take hours: keeps what others wrote
    store.merge_results(
        results,
        command,
        args.command,
        records=records,
        ran=ran,
        configs=configs,
        curves=curves,
        families=families,
    )
    if args.command == "outcomes":
        results["outcomes"].update(tables)
    if args.command == "compare":  # its configs are in "configs"
        for family, result in comparison.items():
            kept = {k: v for k, v in result.items() if k != "configs"}
            results["comparison"][family] = {**kept, "command": command}
    store.DOCS.mkdir(parents=True, exist_ok=True)
    store.RESULTS_JSON.write_text(json.dumps(results, indent=1))
    if args.command == "policy":
        write_policy_figures(results["records"], results["curves"])
    if args.command == "compare":
        write_comparison_figures(results["comparison"])
    store.RESULTS_MD.write_text(
        render_markdown(
            results["records"],
            results["commands"],
            results["configs"],
            results["curves"],
            results["comparison"],
            results["outcomes"],
        )
    )
    print(f"wrote {store.RESULTS_MD} and {store.RESULTS_JSON}")
