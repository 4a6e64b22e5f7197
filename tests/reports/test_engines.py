"""The report command gives the same records whether its runs go through the process pool or Ray."""

from __future__ import annotations

import json

import pytest

from metadreamer_rl.reports import main

ARGV = ["table1", "--families", "navigation2d", "--seeds", "2", "--no-ablations", "--steps", "2"]


def _records(tmp_path, monkeypatch, engine: str) -> list[dict]:
    root = tmp_path / engine
    root.mkdir()
    monkeypatch.chdir(root)
    main([*ARGV, "--jobs", "2", "--engine", engine, "--runs", str(root / "runs")])
    results = json.loads((root / "docs" / "results.json").read_text())
    assert results["commands"]["table1"].endswith(f"--engine {engine} --runs {root / 'runs'}")
    # Wall-clock times are the only values that may differ between two runs of one config.
    return [r for r in results["records"] if "seconds" not in r["metric"]]


def test_the_process_pool_and_ray_give_identical_records(tmp_path, monkeypatch):
    pytest.importorskip("ray")
    pool = _records(tmp_path, monkeypatch, "process")
    ray = _records(tmp_path, monkeypatch, "ray")
    assert {r["seed"] for r in pool} == {0, 1}
    assert len(pool) > 20
    assert ray == pool


def test_an_unknown_engine_or_a_stray_address_stops_before_any_run(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit):
        main([*ARGV, "--engine", "dask"])
    with pytest.raises(SystemExit):
        main([*ARGV, "--ray-address", "ray://head:10001"])
    assert "needs engine='ray'" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()
    assert not (tmp_path / "docs").exists()
