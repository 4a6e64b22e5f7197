"""Writes docs/benchmarks.md from pytest-benchmark JSON files, one section per benchmark group.

Usage: ``python benchmarks/report.py docs/benchmarks/*.json``; new suites add a `SECTIONS` entry.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

DEFAULT_OUTPUT = Path("docs/benchmarks.md")

# The batched CartPole at this batch size must beat gymnasium's single env by this factor.
CARTPOLE_TARGET_BATCH = 4096
CARTPOLE_TARGET_RATIO = 20.0

# The groups of benchmarks/test_metadreamer_speed.py, and the command that runs them.
IMAGINATION_GROUP, SAC_GROUP = "imagination_throughput", "sac_update"
# Imagination (decoder rollouts at B = 256) should beat this family's real env by this factor.
IMAGINATION_TARGET_FAMILY, IMAGINATION_TARGET_RATIO = "walker2d", 20.0
METADREAMER_SPEED_COMMAND = (
    ".venv/bin/pytest benchmarks/test_metadreamer_speed.py --torch-threads 1 "
    "--benchmark-json docs/benchmarks/metadreamer_speed.json"
)

# The batched Highway-Merging env at this batch size must beat its highway-env reference by this
# factor (benchmarks/test_highway_throughput.py, which asserts the same target).
HIGHWAY_GROUP = "highway_throughput"
HIGHWAY_TARGET_BATCH, HIGHWAY_TARGET_RATIO = 1024, 1000.0

# The batched Walker-2D env at this batch size should beat one gymnasium Walker2d-v5 by this
# factor (benchmarks/test_walker_throughput.py).
WALKER_GROUP = "walker_throughput"
WALKER_TARGET_BATCH, WALKER_TARGET_RATIO = 64, 3.0

# A default Navigation-2D run of each baseline must finish within this (benchmarks/
# test_baseline_budget.py, which asserts the same budget on its projection).
BUDGET_GROUP, BUDGET_SECONDS = "baseline_budget", 15 * 60

# One PEARL update beside SAC updates on its networks (benchmarks/test_baseline_budget.py), and
# the iterations of the long PEARL runs of the data-efficiency comparison (`report compare --set
# pearl.algo.iterations=256`: 10x MetaDreamer's real transitions) whose update time it projects.
PEARL_UPDATE_GROUP, PEARL_LONG_ITERATIONS = "pearl_update", 256

# TaskReplay against one TorchRL buffer per task (benchmarks/test_replay_speed.py).
REPLAY_GROUP = "replay_sampling"

# Episodes through TorchRL's rollout against a hand loop of steps (benchmarks/
# test_rollout_overhead.py).
ROLLOUT_GROUP = "rollout_overhead"

# MetaDreamer's real source in this process against worker processes (benchmarks/
# test_real_workers.py).
REAL_WORKERS_GROUP = "real_workers"

# A MetaDreamer iteration's phases per family (benchmarks/test_iteration_profile.py), and the
# most an iteration may take over its SAC updates.
PROFILE_GROUP, PROFILE_TARGET_RATIO = "iteration_profile", 2.0

# An iteration's policy phase (labelling and SAC updates) at the largest replay against the
# smallest (benchmarks/test_relabel_cost.py): at most this ratio.
RELABEL_GROUP, RELABEL_TARGET_RATIO = "relabel_cost", 1.2

# One z-conditioned SAC update may take at most this multiple of the plain TorchRL update, and
# this one of a hand-written plain-torch update of the same networks.
SAC_UPDATE_TARGET_RATIO, SAC_HAND_WRITTEN_TARGET_RATIO = 1.25, 1.3

# CPUs this busy (as a fraction) just before or after the run mean other processes competed.
BUSY_FRACTION = 0.2


@dataclass(frozen=True)
class Run:
    """One pytest-benchmark JSON file: where it lies, the machine and date it records."""

    path: Path
    machine: dict
    datetime: str
    argv: list[str]

    @classmethod
    def load(cls, path: Path) -> tuple[Run, list[dict]]:
        """The run and its benchmark entries."""
        data = json.loads(path.read_text())
        machine = data.get("machine_info", {})
        run = cls(path, machine, data.get("datetime", "unknown"), list(machine.get("argv", [])))
        return run, data.get("benchmarks", [])


@dataclass(frozen=True)
class Section:
    """How to report one benchmark group: its title, the command that runs it, its writer."""

    title: str
    pytest_command: str  # used where the JSON does not record the command line
    write: Callable[[Run, list[dict]], list[str]]


def _fmt(value: float) -> str:
    """A rate with thousands separators and no misleading decimals."""
    return f"{value:,.0f}" if value >= 100 else f"{value:,.1f}"


def _median_s(bench: dict) -> float:
    return bench["stats"]["median"]


def _ms(seconds: float) -> str:
    return f"{seconds * 1e3:.3f} ms"


def _spread(bench: dict) -> str:
    """Interquartile range of the round times, as a percentage of the median."""
    stats = bench["stats"]
    return f"{100 * stats['iqr'] / stats['median']:.0f}%"


def _transition_rate(bench: dict) -> float:
    return bench["extra_info"]["transitions_per_round"] / _median_s(bench)


def _split_reference(run: Run, group: str, benchmarks: list[dict]) -> tuple[dict, list[dict]]:
    """The one benchmark marked ``reference`` and the others, or an error naming the file."""
    references = [b for b in benchmarks if b["extra_info"].get("reference")]
    if len(references) != 1:
        raise ValueError(
            f"{run.path}: {group} needs one reference benchmark, got {len(references)}"
        )
    return references[0], [b for b in benchmarks if b is not references[0]]


def _by_family(benchmarks: list[dict]) -> dict[str, list[dict]]:
    """The benchmarks of each family, in the order the families first appear."""
    families: dict[str, list[dict]] = {}
    for bench in benchmarks:
        families.setdefault(bench["extra_info"]["family"], []).append(bench)
    return families


def _family_references(
    run: Run, group: str, benchmarks: list[dict]
) -> Iterator[tuple[str, dict, list[dict]]]:
    """Each family's name, its reference benchmark and the others, in order of appearance."""
    for family, family_benchmarks in _by_family(benchmarks).items():
        yield family, *_split_reference(run, f"{group} ({family})", family_benchmarks)


def _family_rate_row(family: str, bench: dict, ratio: str) -> str:
    """A table row: family, env, B, env.step calls/s, transitions/s, ratio, rounds, spread."""
    info = bench["extra_info"]
    return (
        f"| {family} | {info['env']} | {info['batch_size']} "
        f"| {_fmt(info['env_steps_per_round'] / _median_s(bench))} "
        f"| {_fmt(_transition_rate(bench))} | {ratio} | {bench['stats']['rounds']} "
        f"| {_spread(bench)} |"
    )


# ---- sections ---------------------------------------------------------------------------------
def env_throughput_section(run: Run, benchmarks: list[dict]) -> list[str]:
    """Steps/s of each batched env and batch size, relative to gymnasium's CartPole-v1."""
    reference, others = _split_reference(run, "env_throughput (gymnasium)", benchmarks)
    gym_rate = _transition_rate(reference)
    rows = sorted(others, key=lambda b: (b["extra_info"]["env"], b["extra_info"]["batch_size"]))
    lines = [
        "One *transition* is one env-step of one task, so one batched `env.step` at batch size B",
        "yields B transitions. Each timed round runs a fixed number of steps (100 batched",
        "`env.step_and_maybe_reset` calls on a pre-drawn random valid action tensor, as a TorchRL",
        "collector loop does, resetting terminated and truncated rows; or 1000 gymnasium",
        "`env.step(action)` calls on `gymnasium.make('CartPole-v1')`, with `env.reset()` when an",
        "episode ends). Rates use the median round time; spread is the interquartile range of",
        "the round times over the median.",
        "",
        "| env | B | env.step calls/s | transitions/s | vs gymnasium CartPole-v1 | rounds "
        "| spread |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    ratios: dict[tuple[str, int], float] = {}
    for bench in [reference, *rows]:
        info = bench["extra_info"]
        median = _median_s(bench)
        rate = _transition_rate(bench)
        ratio = rate / gym_rate
        ratios[info["env"], info["batch_size"]] = ratio
        lines.append(
            f"| {info['env']} | {info['batch_size']} | {_fmt(info['env_steps_per_round'] / median)}"
            f" | {_fmt(rate)} | {ratio:.2f}x | {bench['stats']['rounds']} | {_spread(bench)} |"
        )

    ratio = ratios.get(("CartPoleEnv", CARTPOLE_TARGET_BATCH))
    if ratio is None:
        verdict = f"NOT MEASURED (no CartPoleEnv B={CARTPOLE_TARGET_BATCH} benchmark)"
    else:
        verdict = f"{'PASS' if ratio >= CARTPOLE_TARGET_RATIO else 'FAIL'} (measured {ratio:.1f}x)"
    lines += [
        "",
        f"**Target:** the batched CartPoleEnv at B={CARTPOLE_TARGET_BATCH} must reach at least "
        f"{CARTPOLE_TARGET_RATIO:.0f}x the transitions/s of gymnasium's single-env CartPole-v1 "
        f"measured in the same run: **{verdict}**.",
        "",
        *THREAD_CONTENTION_NOTE,
    ]
    return lines


# Seen on the 2-core development machine (torch 2.13 CPU); keep it in mind reading any run.
THREAD_CONTENTION_NOTE = [
    "Caveat: torch runs `sin`, `cos` and `tanh` on its intra-op threads from a few thousand",
    "elements (4096 were, 1024 were not), so CartPoleEnv steps from B = 1024 on (its reward's",
    "`tanh` sees B x 4 elements) are multi-threaded by default. When another",
    "process holds a core, each such op waits milliseconds for the descheduled thread and",
    "CartPoleEnv at B >= 1024 slows down by 10x or more (B = 4096 was measured at 43 instead of",
    "about 1,070 env.step calls/s). One thread (`--torch-threads 1`) was as fast on an idle",
    "machine and does not collapse. The CPU-load line above flags runs that shared the CPUs.",
]


def _against_reference_section(
    run: Run,
    benchmarks: list[dict],
    *,
    group: str,
    intro: list[str],
    reference_name: str,
    target_batch: int,
    target_ratio: float,
) -> list[str]:
    """Transitions/s of batched envs against one reference env per family, with a verdict."""
    lines = [
        *intro,
        "",
        f"| family | env | B | env.step calls/s | transitions/s | vs {reference_name} | rounds "
        "| spread |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    verdicts = []
    for family, family_benchmarks in _by_family(benchmarks).items():
        reference, batched = _split_reference(run, f"{group} ({family})", family_benchmarks)
        batched.sort(key=lambda b: b["extra_info"]["batch_size"])
        ratio_at_target = None
        for bench in [reference, *batched]:
            info = bench["extra_info"]
            ratio = _transition_rate(bench) / _transition_rate(reference)
            if bench is not reference and info["batch_size"] == target_batch:
                ratio_at_target = max(ratio, ratio_at_target or 0.0)  # the best subject there
            lines.append(_family_rate_row(family, bench, f"{ratio:.1f}x"))
        if ratio_at_target is None:
            verdicts.append(f"{family} NOT MEASURED (no B={target_batch} benchmark)")
        else:
            passed = ratio_at_target >= target_ratio
            verdicts.append(f"{family} **{'PASS' if passed else 'FAIL'}** ({ratio_at_target:.1f}x)")
    return [
        *lines,
        "",
        f"**Target:** the batched env at B={target_batch} must reach at least "
        f"{target_ratio:g}x the transitions/s of {reference_name} measured in "
        f"the same run: {'; '.join(verdicts)}.",
    ]


def highway_throughput_section(run: Run, benchmarks: list[dict]) -> list[str]:
    """Transitions/s of the batched Highway-Merging envs relative to their highway-env reference."""
    intro = [
        "Each timed round of the batched env runs a fixed number of `env.step_and_maybe_reset`",
        "calls (as in the environment-throughput section) on pre-drawn random valid actions; the",
        "reference is the same scenario on highway-env (`reference.py`, one scenario,",
        "`gymnasium.make(REFERENCE_ID).step` with `env.reset()` when an episode ends). Rates use",
        "the median round time; spread is the interquartile range over the median.",
    ]
    return _against_reference_section(
        run,
        benchmarks,
        group=HIGHWAY_GROUP,
        intro=intro,
        reference_name="highway-env",
        target_batch=HIGHWAY_TARGET_BATCH,
        target_ratio=HIGHWAY_TARGET_RATIO,
    )


def walker_throughput_section(run: Run, benchmarks: list[dict]) -> list[str]:
    """Transitions/s of the batched Walker-2D env relative to one gymnasium Walker2d-v5."""
    intro = [
        "Each timed round of the batched env runs a fixed number of `env.step_and_maybe_reset`",
        "calls on pre-drawn random valid actions (the rows stepped in turn on one MuJoCo",
        "model, or split over `simulator_threads` threads with a model each); the reference is",
        "one gymnasium `Walker2d-v5` on random actions, reset when an",
        'episode ends. "MuJoCo alone" is `mujoco.mj_step` for frame_skip steps on one model',
        "with no env code around it: the most one thread can step exact Walker2d-v5 dynamics,",
        "so its ratio bounds what any single-threaded batched env can reach.",
        "Rates use the median round time; spread is the interquartile range over the median.",
    ]
    return _against_reference_section(
        run,
        benchmarks,
        group=WALKER_GROUP,
        intro=intro,
        reference_name="gymnasium Walker2d-v5",
        target_batch=WALKER_TARGET_BATCH,
        target_ratio=WALKER_TARGET_RATIO,
    )


def imagination_throughput_section(run: Run, benchmarks: list[dict]) -> list[str]:
    """Transitions/s of `ImaginedMetaEnv` relative to the real env of the same family."""
    steps = benchmarks[0]["extra_info"]["env_steps_per_round"]
    lines = [
        f"Each timed round runs {steps} batched `env.step_and_maybe_reset` calls (as in the",
        "environment-throughput section) on one fixed random valid action tensor, the same for",
        "the real env of the family and for `ImaginedMetaEnv` (an untrained decoder of",
        "`make_decoder` with `EncoderDecoderConfig`'s sizes, latent_dim 4, physics-informed",
        "where the family has a physics prior, started from the real env's reset observations).",
        "Transitions/s use the median round time. On the cheap torch families the ratio is the",
        f"measurement; on {IMAGINATION_TARGET_FAMILY} (MuJoCo) imagination should reach",
        f"{IMAGINATION_TARGET_RATIO:g}x the real env.",
        "",
        "| family | env | B | env.step calls/s | transitions/s | imagined / real | rounds "
        "| spread |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    summary, ratios = [], []
    for family, family_benchmarks in _by_family(benchmarks).items():
        real, imagined = _split_reference(run, f"{IMAGINATION_GROUP} ({family})", family_benchmarks)
        for bench in [real, *imagined]:
            ratio = _transition_rate(bench) / _transition_rate(real)
            lines.append(_family_rate_row(family, bench, f"{ratio:.2f}x"))
            if bench is not real:
                summary.append(f"{family} {ratio:.2f}x")
                ratios.append((family, ratio))
    verdict = next(
        (
            f"**{'PASS' if r >= IMAGINATION_TARGET_RATIO else 'FAIL'}** ({r:.1f}x)"
            for f, r in ratios
            if f == IMAGINATION_TARGET_FAMILY
        ),
        "NOT MEASURED",
    )
    return [
        *lines,
        "",
        f"Imagined / real transitions/s: {', '.join(summary)}.",
        "",
        f"**Target:** imagined at least {IMAGINATION_TARGET_RATIO:g}x the real "
        f"{IMAGINATION_TARGET_FAMILY} env: {verdict}.",
    ]


def sac_update_section(run: Run, benchmarks: list[dict]) -> list[str]:
    """Time of one z-conditioned SAC update relative to a plain TorchRL SAC update."""
    lines = [
        "One *update* is the loss forward on a fixed batch of transitions, backward of",
        "`loss_actor + loss_qvalue + loss_alpha`, an Adam step and a `SoftUpdate` step; one per",
        "timed round. The z-conditioned agent is `make_sac_agent` / `make_discrete_sac_agent`",
        "with `make_sac_loss`, reading `observation` and `(latent, sample)`; the plain reference",
        "is a `ProbabilisticActor` and `ValueOperator` built directly on `torchrl.modules.MLP`",
        "with a plain `SACLoss` / `DiscreteSACLoss`, reading one `observation` that already holds",
        "the latent. The hand-written update is the same networks in plain torch, CleanRL's",
        "way: no tensordict or wrappers, one Adam per loss (`HandWrittenSAC`). All have the same",
        "widths, parameter counts and loss settings. Times are median round times.",
        "",
        "| family | action space | agent | loss | actor / Q params | B | update time | updates/s "
        "| vs plain | rounds | spread |",
        "|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    verdicts, hand_verdicts = [], []
    for family, family_benchmarks in _by_family(benchmarks).items():
        plain, others = _split_reference(run, f"{SAC_GROUP} ({family})", family_benchmarks)
        agents = {b["extra_info"]["agent"]: b for b in family_benchmarks}
        for bench in [plain, *others]:
            info = bench["extra_info"]
            ratio = _median_s(bench) / _median_s(plain)
            lines.append(
                f"| {family} | {info['action_space']} | {info['agent']} | {info['loss']} "
                f"| {info['actor_params']:,} / {info['qvalue_params']:,} | {info['batch_size']} "
                f"| {_ms(_median_s(bench))} | {_fmt(1 / _median_s(bench))} | {ratio:.2f}x "
                f"| {bench['stats']['rounds']} | {_spread(bench)} |"
            )
            if info["agent"] == "z-conditioned":
                verdict = "PASS" if ratio <= SAC_UPDATE_TARGET_RATIO else "FAIL"
                verdicts.append(f"{info['action_space']} ({family}) **{verdict}** ({ratio:.2f}x)")
        if "z-conditioned" in agents and "hand-written" in agents:
            ratio = _median_s(agents["z-conditioned"]) / _median_s(agents["hand-written"])
            verdict = "PASS" if ratio <= SAC_HAND_WRITTEN_TARGET_RATIO else "FAIL"
            action_space = agents["z-conditioned"]["extra_info"]["action_space"]
            hand_verdicts.append(f"{action_space} ({family}) **{verdict}** ({ratio:.2f}x)")
    targets = [
        "**Target:** one z-conditioned SAC update takes at most "
        f"{SAC_UPDATE_TARGET_RATIO:.2f}x the time of the plain TorchRL update with the same "
        f"networks and batch, measured in the same run: {'; '.join(verdicts)}.",
    ]
    if hand_verdicts:
        targets += [
            "",
            "**Target:** one z-conditioned SAC update takes at most "
            f"{SAC_HAND_WRITTEN_TARGET_RATIO:.2f}x the time of the hand-written update of the "
            f"same networks and batch, measured in the same run: {'; '.join(hand_verdicts)}.",
        ]
    return [*lines, "", *targets]


def baseline_budget_section(run: Run, benchmarks: list[dict]) -> list[str]:
    """Projected default-run times of PEARL and MAML against the budget, MetaDreamer beside."""
    lines = [
        "One training iteration of each method at its Navigation-2D defaults is timed once on",
        "one thread after pretraining; the projected run time adds its iterations and its",
        "evaluations (learning-curve points and the final tests, each timed once).",
        "",
        "| method | iterations | s / iteration | s / evaluation | projected run [s] "
        "| vs MetaDreamer |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    reference, others = _split_reference(run, BUDGET_GROUP, benchmarks)
    verdicts = []
    for bench in [reference, *others]:
        info = bench["extra_info"]
        projected = info["projected_run_seconds"]
        ratio = projected / reference["extra_info"]["projected_run_seconds"]
        lines.append(
            f"| {info['method']} | {info['iterations']} | {info['iteration_seconds']:.1f} "
            f"| {info['evaluation_seconds']:.1f} | {projected:,.0f} | {ratio:.2f}x |"
        )
        if bench is not reference:
            passed = projected < BUDGET_SECONDS
            verdicts.append(f"{info['method']} **{'PASS' if passed else 'FAIL'}**")
    return [
        *lines,
        "",
        f"**Target:** a default Navigation-2D run of each baseline in under "
        f"{BUDGET_SECONDS // 60} minutes: {'; '.join(verdicts)}.",
    ]


_PEARL_SUBJECTS = {
    "sac": "SAC (`SACLoss`, twin Q, no value network), z given",
    "sac+value": "SAC with a value network (`SACLoss` v1, PEARL's), z given",
    "pearl": "`PEARLTrainer.update`: per-task draws, encoder, `PEARLLoss`",
    "metadreamer-sac": "SAC on MetaDreamer's networks, z given",
}


def pearl_update_section(run: Run, benchmarks: list[dict]) -> list[str]:
    """One PEARL update against SAC updates on the same networks and batch."""
    lines = [
        "One update each, at PEARL's Navigation-2D defaults (one meta-batch of RL",
        "transitions): a SAC update with z given on PEARL's networks, the same with PEARL's",
        "value network, PEARL's own update, which also draws its context and RL batches task by",
        "task from the replays and runs the product-of-Gaussians encoder over the context, and,",
        "for scale, the SAC update on MetaDreamer's smaller networks. Times are median round",
        "times.",
        "",
        "| subject | hidden layers | RL batch | context | update time | updates/s | vs SAC "
        "| rounds | spread |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    reference, others = _split_reference(run, PEARL_UPDATE_GROUP, benchmarks)
    for bench in [reference, *others]:
        info = bench["extra_info"]
        lines.append(
            f"| {_PEARL_SUBJECTS.get(info['subject'], info['subject'])} "
            f"| {info['num_layers']} x {info['hidden_dim']} | {info['batch_size']} "
            f"| {info['context_transitions']} | {_ms(_median_s(bench))} "
            f"| {_fmt(1 / _median_s(bench))} | {_median_s(bench) / _median_s(reference):.2f}x "
            f"| {bench['stats']['rounds']} | {_spread(bench)} |"
        )
    pearl = next(b for b in others if b["extra_info"]["subject"] == "pearl")
    updates = pearl["extra_info"]["long_run_updates"]
    hours = updates * _median_s(pearl) / 3600
    return [
        *lines,
        "",
        f"At this rate the {updates:,} updates of a {pearl['extra_info']['long_run_iterations']}"
        f"-iteration PEARL run (the data-efficiency comparison's) take {hours:.1f} h on one "
        "thread, before collection and evaluation.",
    ]


def replay_sampling_section(run: Run, benchmarks: list[dict]) -> list[str]:
    """`TaskReplay` draws against one TorchRL buffer per task sampled in a loop over tasks."""
    lines = [
        "The same Navigation-2D transitions held by `TaskReplay` (every task a row of one",
        "TensorDict) and by the design it replaced, one `TensorDictReplayBuffer` per task sampled",
        "task by task (context windows by TorchRL's `SliceSampler`). Times are median round times",
        "of one draw: MetaDreamer's context windows and PEARL's per-task uniform batches.",
        "",
        "| draw | tasks | drawn per task | per-task TorchRL buffers | TaskReplay | speed-up "
        "| rounds | spread |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    pairs: dict[tuple[str, int], dict[str, dict]] = {}
    for bench in benchmarks:
        info = bench["extra_info"]
        pairs.setdefault((info["operation"], info["num_tasks"]), {})[info["subject"]] = bench
    for (operation, num_tasks), pair in sorted(pairs.items()):
        if set(pair) != {"per_task_torchrl", "task_replay"}:
            raise ValueError(f"{run.path}: {REPLAY_GROUP} {operation} N={num_tasks} lacks a pair")
        reference, subject = pair["per_task_torchrl"], pair["task_replay"]
        lines.append(
            f"| `{operation}` | {num_tasks} | {subject['extra_info']['batch']} "
            f"| {_ms(_median_s(reference))} | {_ms(_median_s(subject))} "
            f"| {_median_s(reference) / _median_s(subject):.1f}x | {subject['stats']['rounds']} "
            f"| {_spread(subject)} |"
        )
    return lines


def rollout_overhead_section(run: Run, benchmarks: list[dict]) -> list[str]:
    """One episode of every task through `EnvBase.rollout` against a hand loop of steps."""
    lines = [
        "One episode of every row of a batched env (the same deterministic policy, the same",
        "starts and returns) played by TorchRL's `env.rollout(horizon, policy,",
        "break_when_all_done=True)`, as meta-test and MAML play theirs, and by a hand loop of",
        "`env.step` and `step_mdp`. Times are median round times of one episode. CartPole's",
        "episodes end when every pole has fallen, so its round times vary with the starts (its",
        "spread); both subjects play the same starts in the same order.",
        "",
        "| family | tasks | horizon | hand loop | rollout | rollout / hand loop | rounds "
        "| spread |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for family, reference, others in _family_references(run, ROLLOUT_GROUP, benchmarks):
        for bench in others:
            info = bench["extra_info"]
            lines.append(
                f"| {family} | {info['num_tasks']} | {info['horizon']} "
                f"| {_ms(_median_s(reference))} | {_ms(_median_s(bench))} "
                f"| {_median_s(bench) / _median_s(reference):.2f}x | {bench['stats']['rounds']} "
                f"| {_spread(bench)} |"
            )
    return lines


def real_workers_section(run: Run, benchmarks: list[dict]) -> list[str]:
    """One iteration's real batch collected in this process and by worker processes."""
    lines = [
        "One round is one iteration's real batch of `MixedSourceCollector` (an episode of every",
        "task under a SAC actor): in this process (`real_workers = 1`, the reference) or split",
        "over worker processes by TorchRL's `MultiSyncCollector`, whose per-batch syncing of the",
        "actor and latents is in the round. The rows act on a fixed latent per task or on the",
        "online posterior of a GRU encoder (the encoder-decoder defaults), which in workers runs",
        "with the policy and is relabelled here for the next latents. Rates use the median",
        "round time.",
        "",
        "| family | latents | tasks | horizon | workers | transitions/s | vs one process "
        "| rounds | spread |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for family, family_benchmarks in _by_family(benchmarks).items():
        by_latents: dict[str, list[dict]] = {}
        for bench in family_benchmarks:
            by_latents.setdefault(bench["extra_info"]["latents"], []).append(bench)
        for latents, subjects in by_latents.items():
            name = f"{REAL_WORKERS_GROUP} ({family}, {latents} latents)"
            reference, others = _split_reference(run, name, subjects)
            for bench in [reference, *sorted(others, key=lambda b: b["extra_info"]["workers"])]:
                info, rate = bench["extra_info"], _transition_rate(bench)
                lines.append(
                    f"| {family} | {latents} | {info['num_tasks']} | {info['horizon']} "
                    f"| {info['workers']} | {_fmt(rate)} "
                    f"| {rate / _transition_rate(reference):.2f}x "
                    f"| {bench['stats']['rounds']} | {_spread(bench)} |"
                )
    return lines


def relabel_cost_section(run: Run, benchmarks: list[dict]) -> list[str]:
    """An iteration's labelling at growing replay sizes, beside its SAC updates."""
    updates, labellings = _split_reference(run, RELABEL_GROUP, benchmarks)
    info = updates["extra_info"]
    update_s = _median_s(updates)
    lines = [
        "Labelling is `prepare_policy_data` of a default Walker-2D R8I8 trainer: drawing the",
        "iteration's real batches and labelling them with the label encoder's online z, with",
        "the replay holding the given number of real transitions, copies of the trainer's",
        'random episodes as they are ("falling", about 20 steps each) or counted as 1000-step',
        'episodes ("upright"). The policy phase is labelling plus the iteration\'s SAC updates',
        f"({info['updates']} x {info['batch_size']}: {update_s:.2f} s, median of "
        f"{updates['stats']['rounds']} rounds, spread {_spread(updates)}), which the",
        "replay's size does not touch; each kind's smallest replay is its reference.",
        "Labelling encodes each drawn episode's prefix once: episodes labelled counts those",
        "of one iteration's draws, which Walker-2D's run defaults take from at most",
        "`label_episodes` episodes where independent draws would meet more.",
        "",
        "| episodes | stored transitions | episodes labelled | labelling | policy phase "
        "| vs reference | rounds | spread |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    by_kind: dict[str, list[dict]] = {}
    for bench in sorted(labellings, key=lambda b: b["extra_info"]["stored"]):
        by_kind.setdefault(bench["extra_info"]["episodes"], []).append(bench)
    verdicts = []
    for kind, subjects in by_kind.items():
        smallest = update_s + _median_s(subjects[0])
        ratio = 1.0
        for bench in subjects:
            phase = update_s + _median_s(bench)
            ratio = phase / smallest
            labelled = bench["extra_info"].get("episodes_labelled")
            lines.append(
                f"| {kind} | {bench['extra_info']['stored']:,} "
                f"| {'-' if labelled is None else f'{labelled:,}'} | {_median_s(bench):.2f} s "
                f"| {phase:.2f} s | {ratio:.2f}x | {bench['stats']['rounds']} "
                f"| {_spread(bench)} |"
            )
        verdict = "PASS" if ratio <= RELABEL_TARGET_RATIO else "FAIL"
        verdicts.append(f"{kind} episodes {verdict} (measured {ratio:.2f}x)")
    lines += [
        "",
        f"**Target:** the policy phase at the largest replay within {RELABEL_TARGET_RATIO}x of "
        f"that at the smallest, measured in the same run: **{'; '.join(verdicts)}**.",
    ]
    return lines


_PROFILE_COLUMNS = (
    ("R", "seconds_R"),
    ("IR", "seconds_IR"),
    ("I", "seconds_I"),
    ("exploration", "seconds_explore"),
    ("labels", "seconds_labels"),
    ("encoder steps", "seconds_encoder"),
    ("SAC updates", "seconds_updates"),
)


def iteration_profile_section(run: Run, benchmarks: list[dict]) -> list[str]:
    """Each family's iteration, phase by phase, with and without the encoder beside SAC."""
    lines = [
        "One MetaDreamer iteration of each family's policy run (its run defaults and leading",
        "data variant), timed phase by phase by the trainer itself (the `seconds_*` metrics",
        "every run logs): collection by source (R: the real envs stepped with the policy; IR,",
        "I: decoder rollouts), the random exploration episode of explore-then-exploit, labelling",
        "the real batches, the encoder-decoder steps and the SAC updates. *Concurrent*: the",
        "encoder steps run on a second thread beside the SAC updates (the default); *sequential*:",
        "one after the other. A learning-curve point's meta-test is paid every `eval_every`",
        "iterations. Medians of the rounds, seconds. The reference for the ratio is the",
        "family's SAC updates alone (its sequential row): beside the encoder steps they share",
        "the cores and take longer.",
        "",
        "| family | variant | mode | iteration | "
        + " | ".join(name for name, _ in _PROFILE_COLUMNS)
        + " | meta-test point (every k) | iteration / SAC updates alone |",
        "|---|---|---|" + "---:|" * (len(_PROFILE_COLUMNS) + 3),
    ]
    verdicts = []
    ordered = sorted(
        benchmarks,
        key=lambda b: (b["extra_info"]["family"], not b["extra_info"]["concurrent"]),
    )
    alone = {
        b["extra_info"]["family"]: b["extra_info"]["phases"]["seconds_updates"]
        for b in benchmarks
        if not b["extra_info"]["concurrent"]
    }
    for bench in ordered:
        info = bench["extra_info"]
        phases = info["phases"]
        cells = " | ".join(
            f"{phases[key]:.2f}" if key in phases else "-" for _, key in _PROFILE_COLUMNS
        )
        if info["family"] not in alone:
            raise ValueError(f"{run.path}: {info['family']} has no sequential profile")
        ratio = phases["seconds_iteration"] / alone[info["family"]]
        mode = "concurrent" if info["concurrent"] else "sequential"
        lines.append(
            f"| {info['family']} | {info['variant']} | {mode} "
            f"| {phases['seconds_iteration']:.2f} | {cells} "
            f"| {phases['seconds_evaluation']:.2f} ({info['eval_every']}) | {ratio:.2f}x |"
        )
        if info["concurrent"]:
            verdict = "PASS" if ratio <= PROFILE_TARGET_RATIO else "FAIL"
            verdicts.append(f"{info['family']} {verdict} ({ratio:.2f}x)")
    lines += [
        "",
        f"**Target:** an iteration (concurrent) within {PROFILE_TARGET_RATIO}x of the time "
        f"of its SAC updates alone: **{'; '.join(verdicts)}**.",
    ]
    return lines


def generic_section(run: Run, benchmarks: list[dict]) -> list[str]:
    """Fallback for a group without its own section: round times and rates."""
    lines = [
        "| benchmark | median round | rounds/s | rounds | spread |",
        "|---|---:|---:|---:|---:|",
    ]
    for bench in sorted(benchmarks, key=lambda b: b["name"]):
        median = _median_s(bench)
        lines.append(
            f"| `{bench['name']}` | {_ms(median)} | {_fmt(1 / median)} "
            f"| {bench['stats']['rounds']} | {_spread(bench)} |"
        )
    return lines


SECTIONS: dict[str, Section] = {
    "env_throughput": Section(
        title="Environment throughput",
        pytest_command=".venv/bin/pytest benchmarks/test_env_throughput.py "
        "--benchmark-json docs/benchmarks/env_throughput.json",
        write=env_throughput_section,
    ),
    IMAGINATION_GROUP: Section(
        title="Imagined against real environment steps",
        pytest_command=METADREAMER_SPEED_COMMAND,
        write=imagination_throughput_section,
    ),
    SAC_GROUP: Section(
        title="z-conditioned SAC update against plain TorchRL SAC",
        pytest_command=METADREAMER_SPEED_COMMAND,
        write=sac_update_section,
    ),
    HIGHWAY_GROUP: Section(
        title="Highway-Merging throughput",
        pytest_command=".venv/bin/pytest benchmarks/test_highway_throughput.py --torch-threads 1 "
        "--benchmark-json docs/benchmarks/highway_throughput.json",
        write=highway_throughput_section,
    ),
    WALKER_GROUP: Section(
        title="Walker-2D throughput",
        pytest_command=".venv/bin/pytest benchmarks/test_walker_throughput.py --torch-threads 1 "
        "--benchmark-json docs/benchmarks/walker_throughput.json",
        write=walker_throughput_section,
    ),
    BUDGET_GROUP: Section(
        title="Baseline run budget",
        pytest_command=".venv/bin/pytest benchmarks/test_baseline_budget.py --torch-threads 1 "
        "--benchmark-json docs/benchmarks/baseline_budget.json",
        write=baseline_budget_section,
    ),
    PEARL_UPDATE_GROUP: Section(
        title="What one PEARL update costs",
        pytest_command=".venv/bin/pytest benchmarks/test_baseline_budget.py --torch-threads 1 "
        "--benchmark-json docs/benchmarks/baseline_budget.json",
        write=pearl_update_section,
    ),
    REPLAY_GROUP: Section(
        title="Per-task replay sampling",
        pytest_command=".venv/bin/pytest benchmarks/test_replay_speed.py --torch-threads 1 "
        "--benchmark-json docs/benchmarks/replay_sampling.json",
        write=replay_sampling_section,
    ),
    RELABEL_GROUP: Section(
        title="Labels at sample time: an iteration's policy phase against the replay's size",
        pytest_command=".venv/bin/pytest benchmarks/test_relabel_cost.py --torch-threads 1 "
        "--benchmark-json docs/benchmarks/relabel_cost.json",
        write=relabel_cost_section,
    ),
    REAL_WORKERS_GROUP: Section(
        title="Real episodes in worker processes",
        pytest_command=".venv/bin/pytest benchmarks/test_real_workers.py --torch-threads 1 "
        "--benchmark-json docs/benchmarks/real_workers.json",
        write=real_workers_section,
    ),
    PROFILE_GROUP: Section(
        title="Where an iteration's time goes, per family",
        pytest_command=".venv/bin/pytest benchmarks/test_iteration_profile.py --torch-threads 1 "
        "--benchmark-json docs/benchmarks/iteration_profile.json",
        write=iteration_profile_section,
    ),
    ROLLOUT_GROUP: Section(
        title="TorchRL's rollout against a hand loop of steps",
        pytest_command=".venv/bin/pytest benchmarks/test_rollout_overhead.py --torch-threads 1 "
        "--benchmark-json docs/benchmarks/rollout_overhead.json",
        write=rollout_overhead_section,
    ),
}


# ---- the document -----------------------------------------------------------------------------
def _machine_line(run: Run) -> str:
    m = run.machine
    cpu = m.get("cpu", {}).get("brand_raw", m.get("processor") or "unknown CPU")
    versions = ", ".join(
        f"{name} {m[key]}"
        for name, key in [
            ("torch", "torch_version"),
            ("torchrl", "torchrl_version"),
            ("tensordict", "tensordict_version"),
            ("gymnasium", "gymnasium_version"),
        ]
        if key in m
    )
    return (
        f"{cpu}, nproc = {m.get('nproc', '?')}, torch.get_num_threads() = "
        f"{m.get('torch_num_threads', '?')}; Python {m.get('python_version', '?')}, {versions}"
    )


def _load_line(run: Run) -> str:
    """How busy the CPUs were just before and just after the run, with a warning if busy."""
    before, after = run.machine.get("cpu_busy_before"), run.machine.get("cpu_busy_after")
    if before is None or after is None:
        return "not recorded"
    line = (
        f"{100 * before:.0f}% busy in the second before the run, {100 * after:.0f}% in the "
        "second after (other processes; the benchmark itself sleeps then)"
    )
    if max(before, after) >= BUSY_FRACTION:
        line += (
            ". **Warning:** other processes shared the CPUs, so the rates below are likely "
            "too low; rerun on an idle machine"
        )
    return line


def _pytest_command(run: Run) -> str | None:
    """The pytest command line recorded in the JSON, with the repo's own paths made relative."""
    if not run.argv:
        return None
    exe = Path(run.argv[0])
    if exe.name != "pytest":
        exe = Path("python -m pytest")
    elif exe.is_absolute() and exe.is_relative_to(Path.cwd()):
        exe = exe.relative_to(Path.cwd())
    return " ".join([exe.as_posix(), *run.argv[1:]])


def _groups(runs: list[tuple[Run, list[dict]]]) -> dict[str, tuple[Run, list[dict]]]:
    """Each benchmark group with the run it comes from; a group must lie in one file."""
    groups: dict[str, tuple[Run, list[dict]]] = {}
    for run, benchmarks in runs:
        for bench in benchmarks:
            group = bench.get("group") or "ungrouped"
            if group in groups and groups[group][0] is not run:
                raise ValueError(f"group {group!r} appears in more than one JSON file")
            groups.setdefault(group, (run, []))[1].append(bench)
    return groups


def render(runs: list[tuple[Run, list[dict]]], report_args: list[str]) -> str:
    """The markdown document for the given runs."""
    groups = _groups(runs)

    report_command = " ".join([".venv/bin/python", "benchmarks/report.py", *report_args])
    lines = [
        "# Benchmarks",
        "",
        "Speed benchmarks of the library (pytest-benchmark). They are not part of the default",
        'test run (`testpaths = ["tests"]`); run each suite by path with the command given in',
        "its section. Raw JSON lies next to this file in `docs/benchmarks/`. This file is",
        f"generated by `{report_command}`: do not edit it by hand.",
    ]
    known = [g for g in SECTIONS if g in groups]
    for group in known + sorted(set(groups) - set(SECTIONS)):
        run, benchmarks = groups[group]
        section = SECTIONS.get(group)
        pytest_command = _pytest_command(run) or (section.pytest_command if section else None)
        command = f"{pytest_command} && {report_command}" if pytest_command else report_command
        lines += [
            "",
            f"## {section.title if section else group}",
            "",
            f"- Command: `{command}`",
            f"- Machine: {_machine_line(run)}",
            f"- CPU load from other processes: {_load_line(run)}",
            f"- Date: {run.datetime}",
            f"- Raw data: `{run.path.as_posix()}`",
            "",
            *(section.write if section else generic_section)(run, benchmarks),
        ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    """Reads the JSON files and writes the markdown report."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("json", nargs="+", type=Path, help="pytest-benchmark JSON files")
    parser.add_argument("-o", "--output", type=Path, default=DEFAULT_OUTPUT)
    args = parser.parse_args(argv)
    runs = [Run.load(path) for path in args.json]
    report_args = [p.as_posix() for p in args.json]
    if args.output != DEFAULT_OUTPUT:
        report_args += ["--output", args.output.as_posix()]
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(render(runs, report_args))
    print(f"wrote {args.output}")
    for group, (run, benchmarks) in _groups(runs).items():  # the verdicts, for a terminal or CI log
        if group in SECTIONS:
            for line in SECTIONS[group].write(run, benchmarks):
                if line.startswith("**Target:**"):
                    print(line)


if __name__ == "__main__":
    main()
