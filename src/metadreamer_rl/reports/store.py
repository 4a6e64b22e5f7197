"""docs/results.json: where it lives, how it is read, and how a command's results merge into it.

It holds ``commands`` (subcommand -> the command line that last ran it; ``table1:{family}`` and
``policy:{family}`` -> the last one that ran that family), ``records`` (one per table, family,
seed, variant and metric), ``configs`` (run name -> the run's config.json), ``curves`` (run
name -> the rows of a policy run's learning_curve.csv), ``comparison`` (family -> the compare
command's learning curves and data-efficiency tables) and ``outcomes`` (Highway-Merging's
scripted-merge tables). A command replaces the records of what it ran (table1: its tables of
the families it ran; policy: the variants of the families it ran) and keeps every other record.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

__all__ = [
    "COMMAND_PREFIX",
    "DOCS",
    "FIGURES",
    "RESULTS_JSON",
    "RESULTS_MD",
    "load_results",
    "merge_results",
    "output_dir",
    "policy_run_name",
    "record",
    "replace_key",
]

DOCS = Path("docs")
RESULTS_JSON = DOCS / "results.json"
RESULTS_MD = DOCS / "results.md"
FIGURES = DOCS / "figures"


@contextlib.contextmanager
def output_dir(path: str | Path) -> Iterator[Path]:
    """Points `DOCS`, `RESULTS_JSON`, `RESULTS_MD` and `FIGURES` at ``path`` while it lasts.

    For ``reports --out DIR``: every writer and renderer reads these names when it runs, so a
    command's whole output goes to ``path`` without each of them taking the folder.
    """
    global DOCS, RESULTS_JSON, RESULTS_MD, FIGURES
    saved = DOCS, RESULTS_JSON, RESULTS_MD, FIGURES
    DOCS = Path(path)
    RESULTS_JSON, RESULTS_MD, FIGURES = DOCS / "results.json", DOCS / "results.md", DOCS / "figures"
    try:
        yield DOCS
    finally:
        DOCS, RESULTS_JSON, RESULTS_MD, FIGURES = saved


COMMAND_PREFIX = "python -m metadreamer_rl.reports"
"""How every recorded command starts."""
# The same code ran under this name before the reports package existed: a recorded command
# reads under the current name.
_FORMER_PREFIX = "python -m metadreamer_rl.evaluation.report"


def load_results(path: Path | None = None) -> dict[str, Any]:
    """The results store, with every section present (empty where nothing ran yet)."""
    path = RESULTS_JSON if path is None else path
    results = json.loads(path.read_text()) if path.exists() else {}
    for key, empty in (
        ("commands", {}),
        ("records", []),
        ("configs", {}),
        ("curves", {}),
        ("comparison", {}),
        ("outcomes", {}),
    ):
        results.setdefault(key, empty)
    results["commands"] = {k: _current(v) for k, v in results["commands"].items()}
    for result in results["comparison"].values():
        if "command" in result:
            result["command"] = _current(result["command"])
    return results


def _current(command: str) -> str:
    if command.startswith(_FORMER_PREFIX):
        return COMMAND_PREFIX + command[len(_FORMER_PREFIX) :]
    return command


def replace_key(record: dict) -> tuple:
    """What a command's records replace: table1 a table's family, policy a family's variant."""
    variant = record["variant"] if record["table"] == "policy" else None
    return record["table"], record["family"], variant


def record(table: str, config: Any, metric: str, value: Any) -> dict[str, Any]:
    """One record of ``metric`` of a run: its table, family, variant and seed from its config."""
    return {
        "table": table,
        "family": config.family,
        "variant": config.variant,
        "seed": config.seed,
        "metric": metric,
        "value": value,
    }


def policy_run_name(family: str, variant: str, seed: int) -> str:
    """`MetaDreamerRunConfig.run_name` of a policy record's run."""
    return f"{family}__{variant}__{seed}"


def merge_results(
    results: dict[str, Any],
    command: str,
    subcommand: str,
    *,
    records: list[dict],
    ran: set[tuple],
    configs: dict[str, dict],
    curves: dict[str, list[dict]],
    families: list[str],
) -> None:
    """Merges one command's output into ``results`` in place (see the module docstring).

    ``ran``: the `replace_key` of what the command ran; ``families``: the families it ran.
    """
    if subcommand == "table1":
        # A family's table1 command is the last one that ran it (records of older commands
        # name the then-last "table1" command).
        for r in results["records"]:
            if r["table"] in ("table1", "ablation"):
                key = f"table1:{r['family']}"
                results["commands"].setdefault(key, results["commands"].get("table1", ""))
        results["commands"].update({f"table1:{family}": command for family in families})
    if subcommand == "policy":
        # A family's policy command is the last one that ran any of its variants.
        results["commands"].update({f"policy:{family}": command for family in families})
    results["configs"].update(configs)
    results["records"] = [r for r in results["records"] if replace_key(r) not in ran] + records
    results["commands"][subcommand] = command
    # the curves of the policy runs that have records, no others
    curves = {**results["curves"], **curves}
    results["curves"] = {
        name: curves[name]
        for r in results["records"]
        if r["table"] == "policy"
        and (name := policy_run_name(r["family"], r["variant"], r["seed"])) in curves
    }
