"""Commands end on Ctrl-C with one line saying where they stopped, and exit code 130."""

from __future__ import annotations

import pytest

from metadreamer_rl.algorithms.loop import TrainingStopped
from metadreamer_rl.experiments.runner import exit_on_interrupt


def test_a_stopped_run_says_where_without_a_traceback(capsys):
    with pytest.raises(SystemExit) as stop, exit_on_interrupt():
        raise TrainingStopped("run stopped at iteration 3 of 10; its checkpoint is saved")
    assert stop.value.code == 130
    assert stop.value.__context__ is None or stop.value.__suppress_context__
    err = capsys.readouterr().err
    assert err.strip() == "stopped: run stopped at iteration 3 of 10; its checkpoint is saved"


def test_an_immediate_interrupt_says_the_runs_resume(capsys):
    with pytest.raises(SystemExit) as stop, exit_on_interrupt():
        raise KeyboardInterrupt
    assert stop.value.code == 130
    assert "runs resume from their last checkpoints when rerun" in capsys.readouterr().err


def test_other_errors_pass_through():
    with pytest.raises(ValueError, match="bad"), exit_on_interrupt():
        raise ValueError("bad")
