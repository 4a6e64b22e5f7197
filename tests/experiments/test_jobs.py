"""`map_jobs`: results in order, and workers that end with a killed parent."""

from __future__ import annotations

import contextlib
import math
import os
import re
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from metadreamer_rl.experiments.jobs import map_jobs


def _square(x: int) -> int:
    return x * x


@pytest.mark.parametrize("workers", [1, 2])
def test_results_come_in_the_order_of_the_jobs(workers):
    assert map_jobs(_square, [3, 1, 2], workers) == [9, 1, 4]


@pytest.mark.parametrize("workers", [0, -1, 2.5, "2", True])
def test_bad_worker_count_is_named_with_what_is_allowed(workers):
    # 2.5 and "2" once failed inside the pool ("'float' object cannot be interpreted as an
    # integer", "'<' not supported between instances of 'str' and 'int'").
    expected = rf"workers must be a positive integer \(1 or more\), got {re.escape(repr(workers))}"
    with pytest.raises(ValueError, match=expected):
        map_jobs(_square, [1], workers)


def _script(tmp_path, body: str) -> subprocess.CompletedProcess:
    """Runs ``body`` as a script that imports TorchRL first (which sets "spawn")."""
    path = tmp_path / "caller.py"
    path.write_text(
        "import torchrl  # noqa: F401\nfrom metadreamer_rl.experiments.jobs import map_jobs\n"
        + textwrap.dedent(body)
    )
    return subprocess.run([sys.executable, str(path)], capture_output=True, text=True, cwd=tmp_path)


def test_a_script_without_a_main_guard_is_refused_before_any_worker_starts(tmp_path):
    result = _script(tmp_path, 'print("work done at import")\nmap_jobs(abs, [-1, -2], 2)\n')
    assert result.returncode != 0
    assert "work done at import" in result.stdout
    assert result.stdout.count("work done at import") == 1  # no worker re-ran the script
    assert "no 'if __name__ == \"__main__\":' guard" in result.stderr
    assert str(tmp_path / "caller.py") in result.stderr


def test_a_guarded_script_runs_its_workers(tmp_path):
    result = _script(
        tmp_path, 'if __name__ == "__main__":\n    print(map_jobs(abs, [-1, -2], 2))\n'
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[1, 2]"


def _fail_first_then_mark(job: tuple[str, int]) -> int:
    folder, index = job
    if index == 0:
        raise RuntimeError("job 0 failed")
    time.sleep(3)
    open(os.path.join(folder, f"{index}.ran"), "w").close()
    return index


def test_a_failing_job_cancels_the_jobs_not_yet_started(tmp_path):
    # The pool used to start every remaining job before the failure surfaced.
    jobs = [(str(tmp_path), index) for index in range(10)]
    with pytest.raises(RuntimeError, match="job 0 failed"):
        map_jobs(_fail_first_then_mark, jobs, 2)
    assert len(list(tmp_path.glob("*.ran"))) < 9


def test_the_progress_bar_counts_finished_jobs(capsys):
    assert map_jobs(_square, [1, 2, 3], 1, progress=True, desc="runs") == [1, 4, 9]
    err = capsys.readouterr().err
    assert "runs: 100%" in err
    assert "3/3" in err


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie (dead, not yet reaped by its new parent) counts as gone, as does a process
    # reaped between the two looks.
    try:
        with open(f"/proc/{pid}/stat") as handle:
            return handle.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_workers_end_when_the_parent_is_killed(tmp_path):
    script = textwrap.dedent(
        f"""
        import os, time
        from metadreamer_rl.experiments.jobs import map_jobs

        def work(i):
            open(os.path.join({str(tmp_path)!r}, f"{{os.getpid()}}.pid"), "w").close()
            time.sleep(120)

        if __name__ == "__main__":
            map_jobs(work, [0, 1], 2)
        """
    )
    (tmp_path / "parent.py").write_text(script)
    parent = subprocess.Popen([sys.executable, str(tmp_path / "parent.py")])
    try:
        deadline = time.monotonic() + 60
        while len(list(tmp_path.glob("*.pid"))) < 2:
            assert time.monotonic() < deadline, "the workers did not start"
            time.sleep(0.1)
        workers = [int(p.stem) for p in tmp_path.glob("*.pid")]
        assert all(_alive(pid) for pid in workers)
        parent.send_signal(signal.SIGKILL)  # no cleanup in the parent at all
        parent.wait()
        deadline = time.monotonic() + 20
        while any(_alive(pid) for pid in workers):
            assert time.monotonic() < deadline, "workers outlived their killed parent"
            time.sleep(0.1)
    finally:
        parent.kill()
        for pid_file in tmp_path.glob("*.pid"):
            with contextlib.suppress(ProcessLookupError):
                os.kill(int(pid_file.stem), signal.SIGKILL)


def test_unknown_engines_and_stray_addresses_are_named():
    with pytest.raises(ValueError, match=r"engine must be one of \('process', 'ray'\), got 'dask'"):
        map_jobs(_square, [1], 1, engine="dask")
    with pytest.raises(ValueError, match="needs engine='ray'"):
        map_jobs(_square, [1], 1, address="ray://head:10001")
    with pytest.raises(ValueError, match="cpus_per_job"):
        map_jobs(_square, [1], 1, cpus_per_job=0)


def test_ray_runs_each_job_as_a_task_in_the_order_of_the_jobs():
    ray = pytest.importorskip("ray")
    # A function of an installed module: Ray's workers import it by name.
    assert map_jobs(math.factorial, [3, 1, 4], 2, engine="ray") == [6, 1, 24]
    assert not ray.is_initialized()  # the local instance it started is shut down
    assert map_jobs(math.factorial, [], 2, engine="ray") == []
