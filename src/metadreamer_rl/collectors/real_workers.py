"""The real source stepped in worker processes, through TorchRL's `MultiSyncCollector`.

Each worker holds its own copy of the policy, which TorchRL keeps in step with the trainer's
(`update_at_each_batch`). So what a worker's rows act on travels with the policy: a fixed
latent per task as a buffer of `TaskLatents`, looked up by each row's ``"task_id"``, or the
online posterior's encoder inside a `PolicyPosterior` (`worker_posterior`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torchrl.collectors import MultiSyncCollector
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType
from torchrl.weight_update import SharedMemWeightSyncScheme

from metadreamer_rl import keys
from metadreamer_rl.modules.latent import checked_latents, checked_replacement

__all__ = ["TaskLatents", "make_real_worker_collector"]


class TaskLatents(TensorDictModuleBase):
    """Writes each row's task latent under ``latent_key``, looked up by its ``"task_id"``.

    The policy-side twin of `LatentContext`: in a worker process the env transform would not
    see the trainer's new latents, but a policy buffer is synced with the policy's weights.

    Args:
        task_ids: ``[N]`` distinct ids of the tasks, in the order of ``latents``' rows.
        latents: ``[N, Z]``, the latent of each task.
        latent_key: where the latent is written.
    """

    latents: torch.Tensor
    row_of: torch.Tensor

    def __init__(
        self,
        task_ids: torch.Tensor,
        latents: torch.Tensor,
        *,
        latent_key: NestedKey = keys.LATENT_SAMPLE,
    ) -> None:
        super().__init__()
        latents = checked_latents(latents, "latents")
        task_ids = torch.as_tensor(task_ids, dtype=torch.long).reshape(-1)
        if len(task_ids) != len(latents) or len(task_ids.unique()) != len(task_ids):
            raise ValueError(
                f"TaskLatents needs one distinct task id per latent: {len(task_ids)} ids "
                f"({len(task_ids.unique())} distinct) for {len(latents)} latents"
            )
        if int(task_ids.min()) < 0:
            raise ValueError(f"task ids must be >= 0, got {int(task_ids.min())}")
        row_of = torch.full((int(task_ids.max()) + 1,), -1, dtype=torch.long)
        row_of[task_ids] = torch.arange(len(task_ids))
        self.in_keys = [keys.TASK_ID]
        self.out_keys = [latent_key]
        self.latent_key = latent_key
        self.register_buffer("latents", latents.clone())
        self.register_buffer("row_of", row_of)

    def set_latents(self, latents: torch.Tensor) -> None:
        """Replaces the latents (same shape ``[N, Z]``); workers get them at their next batch."""
        latents = checked_replacement(latents, self.latents, "one per task; Z is fixed")
        self.latents.copy_(latents)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Sets ``latent_key`` to the latent of each row's ``"task_id"``."""
        ids = tensordict.get(keys.TASK_ID)
        known = (ids >= 0) & (ids < len(self.row_of))
        rows = self.row_of[ids.clamp(0, len(self.row_of) - 1)]
        if not bool((known & (rows >= 0)).all()):
            raise KeyError(f"TaskLatents holds no latent for some of the task ids {ids.tolist()}")
        tensordict.set(self.latent_key, self.latents[rows].to(tensordict.device))
        return tensordict


def make_real_worker_collector(
    env_factories: Sequence[Callable[[], EnvBase]],
    policy: TensorDictModuleBase,
    latents: TensorDictModuleBase,
    *,
    frames_per_row: int,
    rows: Sequence[int],
    exploration_type: ExplorationType,
    reset_at_each_iter: bool,
) -> MultiSyncCollector:
    """A `MultiSyncCollector` stepping one real env per worker, its rows one after another.

    Worker ``i`` steps ``env_factories[i]()`` (``rows[i]`` rows) for ``frames_per_row`` steps a
    batch with ``latents`` (`TaskLatents`, or a `PolicyPosterior`) then ``policy``, both synced
    from this process at every batch.
    As every TorchRL multi-process collector does, it lowers this process's torch threads by the
    number of workers (at least one is left) while it runs and raises them again on shutdown.
    """
    return MultiSyncCollector(
        list(env_factories),
        TensorDictSequential(latents, policy),
        frames_per_batch=[n * frames_per_row for n in rows],
        total_frames=-1,
        exploration_type=exploration_type,
        reset_at_each_iter=reset_at_each_iter,
        cat_results=0,  # the workers' rows one after the other, in the factories' order
        update_at_each_batch=True,  # the trainer's latest actor and latents, every batch
        # Atomic: a worker acts on a private copy, so a batch never mixes two weight versions.
        weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)},
        use_buffers=True,
        auto_register_policy_transforms=False,
    )
