"""Shared setup of the speed benchmarks: a torch-threads option and the machine info in the JSON.

`benchmarks/report.py` reads these machine fields to name the machine the numbers come from.
"""

from __future__ import annotations

import os
import sys
import time

import gymnasium
import pytest
import tensordict
import torch
import torchrl

_CPU_BUSY_START = pytest.StashKey[float | None]()


def _cpu_busy(seconds: float = 1.0) -> float | None:
    """Fraction of all CPUs busy during ``seconds`` in which this process sleeps (Linux only).

    Anything well above 0 means other processes compete with the benchmark for the CPUs.
    """

    def snapshot() -> tuple[int, int]:
        with open("/proc/stat") as stat:
            ticks = [int(x) for x in stat.readline().split()[1:9]]  # user .. steal
        return ticks[3] + ticks[4], sum(ticks)  # idle + iowait, total

    try:
        idle0, total0 = snapshot()
        time.sleep(seconds)
        idle1, total1 = snapshot()
    except OSError:
        return None
    return 1.0 - (idle1 - idle0) / max(total1 - total0, 1)


def pytest_addoption(parser):
    parser.addoption(
        "--torch-threads",
        type=int,
        default=None,
        help="torch.set_num_threads for the benchmark run (default: leave torch's default)",
    )


def pytest_configure(config):
    threads = config.getoption("--torch-threads")
    if threads is not None:
        torch.set_num_threads(threads)
    config.stash[_CPU_BUSY_START] = _cpu_busy()


def pytest_benchmark_update_machine_info(config, machine_info):
    """Adds the library versions, thread counts and CPU load the throughput depends on."""
    machine_info["nproc"] = len(os.sched_getaffinity(0))
    machine_info["torch_version"] = torch.__version__
    machine_info["torch_num_threads"] = torch.get_num_threads()
    machine_info["torchrl_version"] = torchrl.__version__
    machine_info["tensordict_version"] = tensordict.__version__
    machine_info["gymnasium_version"] = gymnasium.__version__
    machine_info["cpu_busy_before"] = config.stash.get(_CPU_BUSY_START, None)
    machine_info["cpu_busy_after"] = _cpu_busy()
    machine_info["argv"] = sys.argv
