# Over 400 lines: one collector for the R, IR and I sources, kept in step.
"""Mixing real (R), imagined-real (IR) and imaginary (I) experience in one TorchRL collector.

The real env's latent comes from a latent provider of `modules.latent` (`LatentContext`, a
fixed latent per task, or `OnlinePosterior`); `MixedSourceCollector` mixes sources by ratio.
"""

from __future__ import annotations

import math
import time
import weakref
from collections import OrderedDict
from collections.abc import Callable, Iterator, Mapping, Sequence
from enum import IntEnum
from functools import partial
from types import MappingProxyType
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.collectors import BaseCollector, Collector
from torchrl.envs import EnvBase, Transform, TransformedEnv
from torchrl.envs.utils import ExplorationType

from metadreamer_rl import keys
from metadreamer_rl.collectors.real_workers import TaskLatents, make_real_worker_collector
from metadreamer_rl.collectors.worker_posterior import PolicyPosterior, with_last_transition
from metadreamer_rl.imagination.imagined_env import ImaginedMetaEnv
from metadreamer_rl.modules.latent import LatentContext, checked_latents

__all__ = [
    "SOURCE_DTYPE",
    "LatentContext",
    "MixedSourceCollector",
    "Source",
]

SOURCE_DTYPE = torch.int64
"""Dtype of the ``"source"`` tag (int64, like ``"task_id"``, so it indexes without a cast)."""


class Source(IntEnum):
    """Where a transition came from; the value is what ``"source"`` holds."""

    REAL = 0
    """R: the policy on a real task's env, conditioned on that task's latent."""
    IMAGINED_REAL = 1
    """IR: the policy on the decoder, conditioned on a real task's latent."""
    IMAGINARY = 2
    """I: the policy on the decoder, conditioned on an interpolated (imaginary) latent."""

    @property
    def label(self) -> str:
        """The paper's letters: ``"R"``, ``"IR"`` or ``"I"``."""
        return _LABELS[self]

    @classmethod
    def from_label(cls, label: str) -> Source:
        """The source of a label (``"R"``, ``"IR"`` or ``"I"``)."""
        for source, name in _LABELS.items():
            if name == label:
                return source
        raise ValueError(f"unknown data source {label!r}; choose from {list(_LABELS.values())}")


_LABELS = {Source.REAL: "R", Source.IMAGINED_REAL: "IR", Source.IMAGINARY: "I"}
_TRAJ_IDS = ("collector", "traj_ids")
_SOURCE_STATE = ("frames", "iter", "traj_pool")  # of a source's `Collector.state_dict`


class MixedSourceCollector(BaseCollector):
    """A TorchRL collector over the three data sources of MetaDreamer (R, IR and I).

    Every batch runs ``round(ratios[s] * frames_per_batch)`` transitions of each enabled source
    ``s`` and yields a `TensorDict` (batch size ``[]``) holding one sub-tensordict ``[rows, T_s]``
    per enabled source under its label ``"R"``, ``"IR"`` or ``"I"``. Every transition carries
    ``"source"`` (a `Source` value, dtype `SOURCE_DTYPE`) and its latent under ``latent_key``
    (root and ``"next"``), as well as ``("collector", "traj_ids")``, unique across sources.
    A ratio of 0 (or a missing one) disables a source: nothing of it is stepped or returned.

    - R: ``real_env`` (one real task per row) wrapped in `LatentContext(real_latents)`, or in
      the latent provider given as ``real_latent_provider`` (e.g. `OnlinePosterior`). Given a
      list of env factories instead, each is stepped in its own process (TorchRL's
      `MultiSyncCollector`, for envs that are slow to step), their rows one after another;
      the latents then travel with the policy: fixed per task (`TaskLatents`), or the online
      posterior on the policy's side (a `PolicyPosterior` as ``real_latent_provider``).
    - IR: ``imagined_real_env``, an `ImaginedMetaEnv` whose rows are the real tasks, each
      repeated ``r`` times (row ``i`` is task ``i // r``); the collector sets its latents to
      ``real_latents.repeat_interleave(r)``, so they always match R's.
    - I: ``imaginary_env``, an `ImaginedMetaEnv` over interpolated latents (its own, or those
      given to `set_latents`).

    Each source is stepped by its own TorchRL `Collector` (auto-reset, trajectory ids,
    exploration mode); episodes continue across batches. The policy is shared, by reference,
    by all of them. Write ``batch["R"]`` to the real replay (B) and ``batch["IR"]`` /
    ``batch["I"]`` to the imaginary one (B~); IR and I have the same keys, so
    ``torch.cat([batch["IR"].reshape(-1), batch["I"].reshape(-1)])`` works.

    Args:
        policy: the z-conditioned policy (e.g. the actor of `make_sac_agent`).
        real_env: the real tasks' batched env, batch ``[N]``, or one factory per worker
            process of such envs (their rows, in order, make the N; task ids distinct).
        real_latents: ``[N, Z]``, the latent of each real task (the IR env's latents; with a
            ``real_latent_provider``, the real env reads z from that instead).
        real_latent_provider: a latent transform for the real env in place of
            `LatentContext(real_latents)`; in worker processes, a `PolicyPosterior`.
        imagined_real_env: the IR env (batch a multiple of N), or None.
        imaginary_env: the I env, or None.
        frames_per_batch: frames of a source of ratio 1 per batch.
        ratios: frames of each source relative to ``frames_per_batch``, by label; default 1 for
            every source given an env. Each source's frames must be a whole multiple of its
            env's batch size.
        total_frames: stop after this many frames over all sources (-1: never).
        exploration_type: exploration mode of the policy while collecting.
        reset_at_each_iter: start fresh episodes at every batch (e.g. short imagined horizons
            from fresh real start states).
        latent_key: where the latent is written and read.

    Example:
        >>> collector = MixedSourceCollector(
        ...     actor, Navigation2DEnv(tasks), z, imagined_real_env=ir_env,
        ...     imaginary_env=i_env, frames_per_batch=800, ratios={"R": 1, "IR": 1, "I": 1})
        >>> batch = collector.next()
        >>> real_replay.extend(batch["R"]); imaginary_buffer.extend(batch["I"].reshape(-1))
    """

    def __init__(
        self,
        policy: TensorDictModuleBase,
        real_env: EnvBase | Sequence[Callable[[], EnvBase]],
        real_latents: torch.Tensor,
        *,
        real_latent_provider: Transform | PolicyPosterior | None = None,
        imagined_real_env: ImaginedMetaEnv | None = None,
        imaginary_env: ImaginedMetaEnv | None = None,
        frames_per_batch: int,
        ratios: Mapping[str, float] | None = None,
        total_frames: int = -1,
        exploration_type: ExplorationType = ExplorationType.RANDOM,
        reset_at_each_iter: bool = False,
        latent_key: NestedKey = keys.LATENT_SAMPLE,
    ) -> None:
        super().__init__()
        if int(frames_per_batch) != frames_per_batch or frames_per_batch < 1:
            raise ValueError(f"frames_per_batch must be a positive integer, got {frames_per_batch}")
        real_latents = checked_latents(real_latents, "real_latents")
        worker_rows, worker_ids = None, None
        if not isinstance(real_env, EnvBase):
            if real_latent_provider is not None and not isinstance(
                real_latent_provider, PolicyPosterior
            ):
                raise ValueError(
                    "real envs in worker processes act on latents that travel with the policy: "
                    "a real_latent_provider there must be a PolicyPosterior (an env transform "
                    "would not see the trainer's updates)"
                )
            worker_rows, worker_ids = self._probe_worker_envs(real_env)
            real_rows = sum(worker_rows)
        else:
            real_rows = real_env.batch_size.numel()
        if real_latents.shape[0] != real_rows or (
            isinstance(real_env, EnvBase) and real_env.batch_size != real_latents.shape[:1]
        ):
            raise ValueError(
                f"real_latents must have one row per real env row: {real_rows} env rows, got "
                f"latents {tuple(real_latents.shape)}"
            )
        for name, env in (
            ("imagined_real_env", imagined_real_env),
            ("imaginary_env", imaginary_env),
        ):
            if env is not None and not isinstance(env, ImaginedMetaEnv):
                raise TypeError(f"{name} must be an ImaginedMetaEnv, got {type(env).__name__}")
        self.policy = policy
        self.latent_key = latent_key
        self.real_workers = 1 if worker_rows is None else len(worker_rows)
        if worker_rows is None:
            self.latent_context = LatentContext(real_latents, latent_key=latent_key)
            self.real_latent_provider = real_latent_provider or self.latent_context
            self._real_base = real_env
            real = TransformedEnv(real_env, self.real_latent_provider)
        else:
            self.latent_context = TaskLatents(worker_ids, real_latents, latent_key=latent_key)
            self.real_latent_provider = real_latent_provider
            self._real_base, real = None, None
            # Worker envs' generators live in their processes, out of a checkpoint's reach; a
            # resume reseeds them from this one, which is saved (see `load_state_dict`). Its
            # seed is torch's (that of the last `torch.manual_seed`): a run's own, drawn without
            # moving the global stream.
            self._worker_seeds = torch.Generator().manual_seed(torch.initial_seed())
            if real_latent_provider is not None:  # its worker envs carry the last transition
                real_env = [partial(with_last_transition, make) for make in real_env]
        envs: dict[Source, EnvBase | None] = {
            Source.REAL: real,
            Source.IMAGINED_REAL: imagined_real_env,
            Source.IMAGINARY: imaginary_env,
        }
        self._envs = envs
        for source in (Source.IMAGINED_REAL, Source.IMAGINARY):
            env = envs[source]
            if env is not None and env.latent_key != latent_key:
                raise ValueError(
                    f"{source.label} env writes its latent under {env.latent_key!r}, the "
                    f"collector uses {latent_key!r}"
                )
        if imagined_real_env is not None:
            self._repeats = self._ir_repeats(imagined_real_env, real_latents)
            imagined_real_env.set_latents(real_latents.repeat_interleave(self._repeats, 0))

        # The real source is always there, in this process or in workers.
        self.ratios = self._checked_ratios(ratios, {**envs, Source.REAL: real_env})
        self.frames_per_source: dict[str, int] = {}
        for source, ratio in self.ratios.items():
            if ratio == 0:
                continue
            env = envs[source]
            frames = ratio * frames_per_batch
            rows = real_rows if source == Source.REAL else env.batch_size.numel()
            if abs(frames - round(frames)) > 1e-6 or round(frames) % rows != 0:
                raise ValueError(
                    f"{source.label}: ratio {ratio} x frames_per_batch {frames_per_batch} = "
                    f"{frames:g} frames is not a whole multiple of its env's {rows} rows"
                )
            self.frames_per_source[source.label] = round(frames)
        if not self.frames_per_source:
            raise ValueError("every data source has ratio 0: nothing to collect")

        self.frames_per_batch = int(frames_per_batch)
        self.requested_frames_per_batch = sum(self.frames_per_source.values())
        self.total_frames = int(total_frames)
        self.exploration_type = exploration_type
        self._frames_collected = 0  # our own counters: BaseCollector's are private
        self._batches = 0
        self._collectors: dict[str, BaseCollector] = {}
        for label, frames in self.frames_per_source.items():
            if label == Source.REAL.label and worker_rows is not None:
                self._collectors[label] = make_real_worker_collector(
                    real_env,
                    policy,
                    self.real_latent_provider or self.latent_context,
                    frames_per_row=frames // real_rows,
                    rows=worker_rows,
                    exploration_type=exploration_type,
                    reset_at_each_iter=reset_at_each_iter,
                )
                # Live workers keep the interpreter from exiting: they are shut down when this
                # collector goes, or at exit, even if nobody calls `shutdown`.
                self._release_workers = weakref.finalize(self, self._collectors[label].shutdown)
                continue
            self._collectors[label] = Collector(
                envs[Source.from_label(label)],
                policy,
                frames_per_batch=frames,
                total_frames=-1,
                exploration_type=exploration_type,
                reset_at_each_iter=reset_at_each_iter,
                # The policy is not recurrent: it needs no InitTracker/primer on the envs.
                auto_register_policy_transforms=False,
            )
        self._iterators: dict[str, Iterator[TensorDictBase]] = {}
        self.seconds: dict[str, float] = {}
        """Wall-clock seconds each source took in the last batch, by label."""
        self.closed = False

    # ---- configuration ------------------------------------------------------------------------
    @staticmethod
    def _probe_worker_envs(
        factories: Sequence[Callable[[], EnvBase]],
    ) -> tuple[list[int], torch.Tensor]:
        """Rows and task ids of the envs the factories make (each built once, here).

        In a fork of torch's RNG: a factory may seed torch for its worker (`seeded_worker_env`
        does), which must not reseed this process.
        """
        factories = list(factories)
        if not factories or not all(callable(f) for f in factories):
            raise TypeError("real_env must be an EnvBase or a non-empty list of env factories")
        rows, ids = [], []
        for factory in factories:
            with torch.random.fork_rng(devices=[]):
                env = factory()
            try:
                if len(env.batch_size) != 1:
                    raise ValueError(
                        f"a real worker env must have a batch of rows [n], got "
                        f"{tuple(env.batch_size)}"
                    )
                rows.append(env.batch_size[0])
                ids.append(env.reset().get(keys.TASK_ID).reshape(-1).cpu())
            finally:
                env.close()
        return rows, torch.cat(ids)

    @staticmethod
    def _ir_repeats(env: ImaginedMetaEnv, real_latents: torch.Tensor) -> int:
        M, N = env.batch_size[0], real_latents.shape[0]
        if M % N != 0:
            raise ValueError(
                f"the IR env's batch size ({M}) must be a multiple of the number of real "
                f"tasks ({N}): each real task gets the same number of imagined rows"
            )
        if env.latents.shape[-1] != real_latents.shape[-1]:
            raise ValueError(
                f"the IR env has latents of size {env.latents.shape[-1]}, real_latents of size "
                f"{real_latents.shape[-1]}"
            )
        return M // N

    @staticmethod
    def _checked_ratios(
        ratios: Mapping[str, float] | None, envs: Mapping[Source, object]
    ) -> dict[Source, float]:
        if ratios is None:
            ratios = {s.label: 1.0 for s, env in envs.items() if env is not None}
        out = dict.fromkeys(Source, 0.0)
        for label, ratio in ratios.items():
            source = Source.from_label(label)
            ratio = float(ratio)
            if not math.isfinite(ratio) or ratio < 0:
                raise ValueError(f"ratio of {label} must be finite and >= 0, got {ratio}")
            if ratio > 0 and envs[source] is None:
                raise ValueError(f"ratio of {label} is {ratio} but no env was given for it")
            out[source] = ratio
        return out

    @property
    def sources(self) -> tuple[str, ...]:
        """Labels of the enabled sources, in the order they are collected."""
        return tuple(self._collectors)

    @property
    def source_collectors(self) -> Mapping[str, BaseCollector]:
        """The TorchRL collector stepping each enabled source, by label (read-only)."""
        return MappingProxyType(self._collectors)

    @property
    def real_env(self) -> TransformedEnv | None:
        """The real env, wrapped in its latent provider (None: it runs in worker processes)."""
        return self._envs[Source.REAL]

    @property
    def imagined_real_env(self) -> ImaginedMetaEnv | None:
        """The IR env, or None."""
        return self._envs[Source.IMAGINED_REAL]

    @property
    def imaginary_env(self) -> ImaginedMetaEnv | None:
        """The I env, or None."""
        return self._envs[Source.IMAGINARY]

    @property
    def real_latents(self) -> torch.Tensor:
        """The real tasks' latents, ``[N, Z]``."""
        return self.latent_context.latents

    @property
    def imaginary_latents(self) -> torch.Tensor | None:
        """The imaginary tasks' latents, ``[M, Z]``, or None without an I env."""
        env = self.imaginary_env
        return None if env is None else env.latents

    def set_latents(
        self,
        real: torch.Tensor | None = None,
        imaginary: torch.Tensor | None = None,
        *,
        imagined_real_starts: torch.Tensor | None = None,
        imaginary_starts: torch.Tensor | None = None,
    ) -> None:
        """Replaces the latents (and, if given, the imagined envs' start pools).

        ``real`` ``[N, Z]`` goes to the real env's `LatentContext` (which a ``real_latent_provider``
        replaces: it then sets the IR env's latents only) and, repeated, to the IR env;
        ``imaginary`` to the I env (same shape as before: build a new collector to change the
        number of imaginary tasks). The sources whose latents change start new episodes.
        """
        changed: set[Source] = set()
        if real is not None:
            real = checked_latents(real, "real latents")
            self.latent_context.set_latents(real)
            changed.add(Source.REAL)
            if self.imagined_real_env is not None:
                self.imagined_real_env.set_latents(
                    real.repeat_interleave(self._repeats, 0), imagined_real_starts
                )
                changed.add(Source.IMAGINED_REAL)
        elif imagined_real_starts is not None:
            raise ValueError("imagined_real_starts go with new real latents")
        if imaginary is not None:
            if self.imaginary_env is None:
                raise ValueError("no imaginary env: cannot set imaginary latents")
            self.imaginary_env.set_latents(imaginary, imaginary_starts)
            changed.add(Source.IMAGINARY)
        elif imaginary_starts is not None:
            raise ValueError("imaginary_starts go with new imaginary latents")
        self.reset(sources=[s.label for s in changed])

    def reset(self, sources: list[str] | None = None) -> None:
        """Starts new episodes in the given enabled sources (default: all)."""
        for label in self.sources if sources is None else sources:
            if label in self._collectors:
                self._collectors[label].reset()

    # ---- collection ---------------------------------------------------------------------------
    def iterator(self) -> Iterator[TensorDictBase]:
        """Yields one mixed batch per iteration until ``total_frames`` is reached."""
        while self.total_frames < 0 or self._frames_collected < self.total_frames:
            yield self._collect()

    def _collect(self) -> TensorDictBase:
        self._batches += 1
        out: dict[str, TensorDictBase] = {}
        self.seconds = {}
        for label, collector in self._collectors.items():
            if label not in self._iterators:
                self._iterators[label] = collector.iterator()
            start = time.perf_counter()
            data = next(self._iterators[label])
            self.seconds[label] = time.perf_counter() - start
            tag = torch.full(
                data.batch_size,
                int(Source.from_label(label)),
                dtype=SOURCE_DTYPE,
                device=data.device,
            )
            data.set(keys.SOURCE, tag)
            if label == Source.REAL.label and self.real_workers > 1:
                data = self._with_next_latents(data)
            # Each source's collector numbers its own trajectories from 0; interleaving the
            # numbers (id * sources + source) makes them unique across sources.
            ids = data.get(_TRAJ_IDS, None)
            if ids is not None:
                data.set(_TRAJ_IDS, ids * len(Source) + int(Source.from_label(label)))
            out[label] = data
        self._frames_collected += sum(data.numel() for data in out.values())
        devices = {data.device for data in out.values()}
        return TensorDict(out, batch_size=[], device=devices.pop() if len(devices) == 1 else None)

    def _with_next_latents(self, data: TensorDictBase) -> TensorDictBase:
        """A worker batch with the latents of s' (the policy wrote only those of s)."""
        provider = self.real_latent_provider
        if provider is None:  # fixed per task: that of s
            data.get(keys.NEXT).set(self.latent_key, data.get(self.latent_key).clone())
            return data
        data.get(keys.NEXT).set(self.latent_key, provider.next_latents(data).to(data.device))
        return data.exclude(keys.LAST_TRANSITION, (keys.NEXT, keys.LAST_TRANSITION))

    def stats(self, workers: str = "aggregate") -> dict[str, int | float | bool]:
        """`BaseCollector.stats`'s counters over all sources: frames, batches, totals.

        ``workers`` is accepted for the interface: the sources run in this process.
        """
        stats = {"frames": self._frames_collected, "batches": self._batches}
        stats["requested_frames_per_batch"] = self.requested_frames_per_batch
        if self.total_frames >= 0:
            stats["total_frames"] = self.total_frames
            stats["completed"] = self._frames_collected >= self.total_frames
        return stats

    def set_seed(self, seed: int, static_seed: bool = False) -> int:
        """Seeds the envs of all sources in turn (R, IR, I); returns the last seed."""
        for source, env in self._envs.items():
            if env is not None:
                seed = env.set_seed(seed, static_seed=static_seed)
            elif source == Source.REAL:  # its envs are the workers'
                seed = self._collectors[source.label].set_seed(seed, static_seed=static_seed)
        return seed

    def update_policy_weights_(
        self,
        policy_or_weights: TensorDictBase | TensorDictModuleBase | dict | None = None,
        *,
        worker_ids: Any = None,
        **kwargs: Any,
    ) -> None:
        """Forwards a weight update to every source's collector (a no-op for a shared policy)."""
        for collector in self._collectors.values():
            collector.update_policy_weights_(policy_or_weights, worker_ids=worker_ids, **kwargs)

    def shutdown(
        self,
        timeout: float | None = None,
        close_env: bool = True,
        raise_on_error: bool = True,
    ) -> None:
        """Shuts down every source's collector (closing the envs when ``close_env``)."""
        if self.closed:
            return
        self.closed = True
        for collector in self._collectors.values():
            collector.shutdown(timeout=timeout, close_env=close_env, raise_on_error=raise_on_error)
        if self.real_workers > 1:
            self._release_workers.detach()
        self._iterators.clear()

    # ---- checkpoints --------------------------------------------------------------------------
    def _generators(self) -> dict[str, torch.Generator]:
        envs = {
            Source.REAL: self._real_base,
            Source.IMAGINED_REAL: self.imagined_real_env,
            Source.IMAGINARY: self.imaginary_env,
        }
        # Envs of this library expose the generator their start states come from; others are
        # seeded through set_seed only.
        generators = {source.label: getattr(env, "generator", None) for source, env in envs.items()}
        if self.real_workers > 1:
            generators[Source.REAL.label] = self._worker_seeds
        return {label: g for label, g in generators.items() if isinstance(g, torch.Generator)}

    def state_dict(self) -> OrderedDict:
        """Latents, start pools, env generator states and counters (not the policy)."""
        starts = {}
        for source in (Source.IMAGINED_REAL, Source.IMAGINARY):
            env = self._envs[source]
            if env is not None:
                starts[source.label] = env.start_observations.clone()
        return OrderedDict(
            real_latents=self.real_latents.clone(),
            imaginary_latents=None
            if self.imaginary_latents is None
            else self.imaginary_latents.clone(),
            start_observations=starts,
            generators={label: g.get_state() for label, g in self._generators().items()},
            frames=self._frames_collected,
            iter=self._batches - 1,  # TorchRL's convention: the index of the last batch
            # Each source collector's counters and trajectory-id pool, through its public
            # state_dict (its env and policy state belong to this collector and the trainer).
            sources={
                label: {k: v for k, v in c.state_dict().items() if k in _SOURCE_STATE}
                for label, c in self._collectors.items()
                if isinstance(c, Collector)  # a worker collector's state is its workers'
            },
        )

    def load_state_dict(self, state_dict: Mapping[str, Any], *, reset: bool = True) -> None:
        """Restores a `state_dict`; every source then starts new episodes.

        Environment states in mid-episode are not saved, so a resumed collector continues with
        fresh episodes drawn from the restored generators. ``reset=False`` leaves starting them
        to the caller (a `set_latents` or `reset` before the next batch), so that those draws
        are the first from the restored streams, as they would have been without the pause.
        """
        starts = state_dict["start_observations"]
        self.latent_context.set_latents(state_dict["real_latents"])
        if self.imagined_real_env is not None:
            self.imagined_real_env.set_latents(
                self.real_latents.repeat_interleave(self._repeats, 0), starts.get("IR")
            )
        if self.imaginary_env is not None:
            if state_dict["imaginary_latents"] is None:
                raise ValueError(
                    "the state has no imaginary latents but this collector has an I env"
                )
            self.imaginary_env.set_latents(state_dict["imaginary_latents"], starts.get("I"))
        # States saved before "sources" existed held one shared id pool, dropped here: their
        # resumed trajectory ids restart, which nothing reads.
        for label, source_state in state_dict.get("sources", {}).items():
            if label in self._collectors:
                self._collectors[label].load_state_dict(dict(source_state), strict=False)
        self._frames_collected = int(state_dict["frames"])
        self._batches = int(state_dict["iter"]) + 1
        generators = self._generators()
        for label, gen_state in state_dict["generators"].items():
            if label in generators:
                generators[label].set_state(gen_state)
        if self.real_workers > 1:
            # Seeded from the restored generator: a resume is reproducible and each run's own
            # (the worker envs' own generator states are not saved, so it is not the unpaused
            # run's continuation).
            seed = int(torch.randint(2**31, (), generator=self._worker_seeds))
            self._collectors[Source.REAL.label].set_seed(seed)
        if reset:
            self.reset()

    def __repr__(self) -> str:
        mix = ", ".join(f"{label}={n}" for label, n in self.frames_per_source.items())
        return f"{type(self).__name__}(frames per batch: {mix}, total_frames={self.total_frames})"
