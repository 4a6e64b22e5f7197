"""The hydra recipe recipes/compare: config checks, a tiny end-to-end comparison and its resume."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from hydra.errors import ConfigCompositionException, MissingConfigException
from recipe_helpers import compose_recipe, help_sections, load_recipe

from metadreamer_rl.experiments import comparison
from metadreamer_rl.experiments.comparison import comparison_runs, method_names, parse_method

REPO = Path(__file__).resolve().parents[2]
RECIPE = REPO / "recipes" / "compare"
TIMEOUT = 300
METHODS = "methods=[PEARL-R8,MetaDreamer-R8I8,MAML-R8]"
# Tiny budgets for all three methods: two iterations of little work each.
TINY = [
    METHODS,
    "seeds=[0]",
    "overrides.metadreamer.logger=none",
    "overrides.metadreamer.loop={iterations:2,encoder_pretrain_steps:3,"
    "encoder_steps_per_iteration:2,policy_updates_per_iteration:2,batch_size:16,hidden_dim:16,"
    "initial_episodes:1,posterior_windows:2,imagined_rollouts_per_task:2,"
    "num_imaginary_tasks:2,imagination_horizon:5,active_kl_threshold:0.0,"
    "interpolation_tolerance:0.0}",
    "overrides.metadreamer.model={latent_dim:2,encoder_hidden_dim:16,decoder_hidden_dim:16,"
    "context_length:8,windows_per_task:2,min_context_length:2}",
    "overrides.pearl.logger=none",
    "overrides.pearl.algo={iterations:2,hidden_dim:16,num_layers:1,encoder_hidden_dim:16,"
    "encoder_num_layers:1,meta_batch:4,batch_size_per_task:4,embedding_batch_size:8,"
    "initial_episodes:1,tasks_per_iteration:2,prior_episodes:1,extra_posterior_episodes:0,"
    "train_steps_per_iteration:2,eval_context_steps:10}",
    "overrides.maml.logger=none",
    "overrides.maml.algo={iterations:2,meta_batch_size:2,trajectories_per_task:2,hidden_dim:8}",
]


def _run_recipe(tmp: Path, *overrides: str) -> subprocess.CompletedProcess:
    command = [
        sys.executable,
        str(RECIPE / "train.py"),
        *TINY,
        f"runs_dir={tmp / 'runs'}",
        f"output_dir={tmp / 'out'}",
        *overrides,
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HYDRA_FULL_ERROR": "0"}
    result = subprocess.run(
        command, cwd=REPO, env=env, capture_output=True, text=True, timeout=TIMEOUT
    )
    assert result.returncode == 0, f"{command} failed:\n{result.stdout}\n{result.stderr}"
    return result


class TestArguments:
    def test_defaults_are_the_issue_methods_and_three_seeds(self):
        cfg = compose_recipe(RECIPE)
        arguments = load_recipe(RECIPE).comparison_arguments(cfg)
        assert arguments["methods"][:2] == ["PEARL-R8", "PEARL-R16"]
        assert "MAML-R8" in arguments["methods"]
        assert arguments["seeds"] == [0, 1, 2]
        assert arguments["reference"] == "PEARL-R8"
        without_pearl = compose_recipe(RECIPE, "methods=[MetaDreamer-R8I8,MAML-R8]")
        arguments = load_recipe(RECIPE).comparison_arguments(without_pearl)
        assert arguments["reference"] == "MetaDreamer-R8I8"  # the first method

    def test_the_methods_group_offers_every_method_as_what_its_name_says(self):
        # On the point robot, the one family where the *_ref variants apply too.
        cfg = compose_recipe(
            RECIPE, f"methods=[{','.join(method_names())}]", "families=[point_robot]"
        )
        assert list(cfg.methods) == list(method_names())
        for name, option in cfg.methods.items():
            assert (option.algorithm, option.variant) == parse_method(name)
        assert load_recipe(RECIPE).comparison_arguments(cfg)["methods"] == list(method_names())

    def test_the_selection_keeps_its_order(self):
        cfg = compose_recipe(RECIPE, "methods=[MAML-R16,PEARL-R8,MetaDreamer-oracle]")
        arguments = load_recipe(RECIPE).comparison_arguments(cfg)
        assert arguments["methods"] == ["MAML-R16", "PEARL-R8", "MetaDreamer-oracle"]

    def test_an_unknown_or_empty_selection_is_refused(self):
        with pytest.raises(MissingConfigException, match="methods/SAC-R8"):
            compose_recipe(RECIPE, "methods=[SAC-R8]")
        with pytest.raises(ValueError, match="selects no method"):
            load_recipe(RECIPE).comparison_arguments(compose_recipe(RECIPE, "methods=[]"))

    def test_help_shows_each_methods_real_defaults(self):
        config, defaults, header = help_sections(RECIPE, "methods=[PEARL-R8,MetaDreamer-R8I8]")
        assert header.startswith("what each null under overrides takes, per method, on navi")
        assert set(defaults) == {"PEARL-R8", "MetaDreamer-R8I8"}
        assert set(defaults["PEARL-R8"]["algo"]) == set(config["overrides"]["pearl"]["algo"])
        assert defaults["PEARL-R8"]["algo"]["reward_scale"] == 100.0  # Navigation-2D's own
        assert defaults["MetaDreamer-R8I8"]["model"]["alpha_imagined"] == 200.0  # its own too
        assert defaults["MetaDreamer-R8I8"]["logger"] == "csv"

    def test_help_lists_the_methods(self):
        result = subprocess.run(
            [sys.executable, str(RECIPE / "train.py"), "--help"],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=TIMEOUT,
        )
        assert result.returncode == 0, result.stderr
        listed = next(line for line in result.stdout.splitlines() if line.startswith("methods:"))
        assert sorted(listed.removeprefix("methods:").strip().split(", ")) == sorted(method_names())

    def test_the_documented_override_examples_work_as_written(self):
        # "overrides.pearl.algo.iterations=10" once needed a leading "+" ("Key 'algo' is not
        # in struct"). The examples are read from config.yaml's own comments.
        config = (RECIPE / "config.yaml").read_text()
        examples = re.findall(r"python recipes/compare/train.py (overrides\.\S+)", config)
        examples += re.findall(r"^#\s+(overrides\.\S+)", config, flags=re.MULTILINE)
        assert len(examples) == 4
        module = load_recipe(RECIPE)
        for example in examples:
            path, value = example.split("=")
            method, *fields = path.removeprefix("overrides.").split(".")
            expected = json.loads(value)
            for name in reversed(fields):
                expected = {name: expected}
            arguments = module.comparison_arguments(compose_recipe(RECIPE, example))
            overrides = arguments["overrides"][method]
            assert {k: v for k, v in overrides.items() if v} == expected, example

    def test_unset_overrides_leave_the_library_defaults(self):
        arguments = load_recipe(RECIPE).comparison_arguments(compose_recipe(RECIPE))
        runs = comparison_runs(["navigation2d"], ["PEARL-R8", "MetaDreamer-R8I8"], [0], "runs")
        configs = [run.config.to_dict() for run in runs]
        with_overrides = comparison_runs(
            ["navigation2d"], ["PEARL-R8", "MetaDreamer-R8I8"], [0], "runs", arguments["overrides"]
        )
        assert [run.config.to_dict() for run in with_overrides] == configs

    def test_zero_jobs_and_no_seeds_are_named_before_any_run(self, monkeypatch):
        # Once "workers must be at least 1, got 0" and a ZeroDivisionError.
        module = load_recipe(RECIPE)
        ran = []
        monkeypatch.setattr(comparison, "map_jobs", lambda *a, **k: ran.append(a))
        cfg = compose_recipe(RECIPE, "jobs=0")
        with pytest.raises(
            ValueError, match=r"jobs must be a positive integer \(1 or more\), got 0"
        ):
            comparison.run_comparison(list(cfg.families), **module.comparison_arguments(cfg))
        with pytest.raises(ValueError, match=r"seeds must name at least one, got \[\]"):
            module.comparison_arguments(compose_recipe(RECIPE, "seeds=[]"))
        assert ran == []

    def test_a_bad_field_or_reference_fails_before_any_run(self):
        module = load_recipe(RECIPE)
        # The overrides are typed keys: a field PEARLConfig lacks is refused as hydra composes.
        with pytest.raises(ConfigCompositionException) as error:
            compose_recipe(RECIPE, "overrides.pearl.algo={learning_rate:0.1}")
        assert "'learning_rate' not in 'PEARLAlgoFields'" in str(error.value.__cause__)
        with pytest.raises(ValueError, match="reference"):
            module.comparison_arguments(
                compose_recipe(RECIPE, "methods=[MAML-R8]", "reference=PEARL-R8")
            )


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("compare")
    return tmp, _run_recipe(tmp)


class TestEndToEnd:
    def test_writes_table_figure_and_data(self, finished):
        tmp, result = finished
        out = tmp / "out"
        assert (out / "navigation2d__comparison.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        table = (out / "navigation2d__comparison.md").read_text()
        assert "ratio to PEARL-R8" in table
        data = json.loads((out / "navigation2d__comparison.json").read_text())
        rows = {row["method"]: row for row in data["efficiency"]["rows"]}
        assert set(rows) == {"PEARL-R8", "MetaDreamer-R8I8", "MAML-R8"}
        assert all(row["seeds"] == 1 for row in rows.values())
        assert "ratio to PEARL-R8" in result.stdout

    def test_every_method_ran_in_its_own_directory(self, finished):
        tmp, _ = finished
        runs = tmp / "runs"
        assert (runs / "policy" / "navigation2d__R8I8__0" / "metrics.json").exists()
        assert (runs / "baselines" / "navigation2d__pearl-R8__0" / "metrics.json").exists()
        assert (runs / "baselines" / "navigation2d__maml-R8__0" / "metrics.json").exists()

    def test_rerun_reuses_finished_runs(self, finished):
        tmp, _ = finished
        checkpoints = sorted((tmp / "runs").rglob("checkpoint.torchrl"))
        assert len(checkpoints) == 3
        before = [path.stat().st_mtime_ns for path in checkpoints]
        _run_recipe(tmp)
        assert [path.stat().st_mtime_ns for path in checkpoints] == before  # nothing retrained
        data = json.loads((tmp / "out" / "navigation2d__comparison.json").read_text())
        assert len(data["efficiency"]["rows"]) == 3

    def test_an_interrupted_baseline_resumes_from_its_checkpoint(self, finished):
        tmp, _ = finished
        run_dir = tmp / "runs" / "baselines" / "navigation2d__pearl-R8__0"
        (run_dir / "metrics.json").unlink()  # as if killed after its last checkpoint
        curve_before = (run_dir / "learning_curve.csv").read_text()
        _run_recipe(tmp, "methods=[PEARL-R8]")
        assert (run_dir / "metrics.json").exists()
        assert (run_dir / "learning_curve.csv").read_text() == curve_before
