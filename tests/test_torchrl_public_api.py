"""The package uses public TorchRL names only, so a minor TorchRL release cannot break it.

Two checks over the source: no underscored name is imported from ``torchrl``, and no private
attribute of the TorchRL classes the package builds on (envs, transforms, collectors, losses,
replay buffers) is read, written or named in a string (``getattr(loss, "_version")``), except
the hooks TorchRL documents for subclasses to override.
"""

from __future__ import annotations

import ast
from pathlib import Path

import torch
from torchrl.collectors import BaseCollector, Collector
from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer
from torchrl.envs import EnvBase, PendulumEnv, StepCounter, Transform, TransformedEnv
from torchrl.envs.model_based import ModelBasedEnvBase
from torchrl.objectives import DiscreteSACLoss, LossModule, SACLoss, SoftUpdate

import metadreamer_rl
from metadreamer_rl.families import Navigation2DEnv
from metadreamer_rl.modules.actor_critic import make_sac_agent, make_sac_loss, make_value_network

PACKAGE = Path(metadreamer_rl.__file__).parent
BASES = (EnvBase, Transform, TransformedEnv, ModelBasedEnvBase, BaseCollector, Collector)
BASES += (LossModule, SACLoss, DiscreteSACLoss, SoftUpdate)
BASES += (TensorDictReplayBuffer, LazyTensorStorage, SliceSampler)
# What TorchRL's docs tell subclasses to implement (EnvBase, Transform, LossModule), and the
# reset key "_reset" of its done/reset protocol.
DOCUMENTED_HOOKS = {"_step", "_reset", "_set_seed", "_call", "_apply_transform", "_inv_call"}
DOCUMENTED_HOOKS |= {"_inv_apply_transform", "_reset_env_preprocess"}
DOCUMENTED_HOOKS |= {"_forward_value_estimator_keys"}


def _private_names() -> set[str]:
    """Underscored attributes of the bases and of live instances (set in ``__init__``)."""
    env = TransformedEnv(PendulumEnv(), StepCounter())
    collector = Collector(env, None, frames_per_batch=4, total_frames=8)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(8), sampler=SliceSampler(slice_len=2))
    nets = {"latent_dim": 2, "hidden_dim": 8, "num_layers": 1}
    actor, qvalue = make_sac_agent(Navigation2DEnv, **nets)
    value = make_value_network(Navigation2DEnv, **nets)
    losses = [make_sac_loss(actor, qvalue, discrete=False, value_network=value).loss]
    losses.append(make_sac_loss(actor, qvalue, discrete=False).loss)
    instances = (env, env.base_env, env.transform, collector, buffer, buffer.storage, *losses)
    module = set(vars(torch.nn.Module()))
    # torch.nn.Module's own internals are torch's, not TorchRL's; an instance attribute that
    # TorchRL sets over a class attribute of nn.Module (SACLoss._version) is TorchRL's.
    names = {n for base in BASES for n in dir(base)} - set(dir(torch.nn.Module)) - module
    names |= {n for obj in (*instances, buffer.sampler) for n in vars(obj)} - module
    return {n for n in names if n.startswith("_") and not n.startswith("__")} - DOCUMENTED_HOOKS


PRIVATE = _private_names()


def _named(node: ast.AST) -> str | None:
    if isinstance(node, ast.Attribute):
        return node.attr
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return node.value
    if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
        return node.name
    return None


def _uses(source: str) -> tuple[set[str], set[str]]:
    """Underscored names imported from torchrl, and private TorchRL attributes named."""
    imported, named = set(), set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("torchrl"):
            private_module = any(part.startswith("_") for part in node.module.split("."))
            imported |= {
                f"{node.module}.{alias.name}"
                for alias in node.names
                if alias.name.startswith("_") or private_module
            }
        elif isinstance(node, ast.Import):
            imported |= {
                a.name for a in node.names if a.name.startswith("torchrl") and "._" in a.name
            }
        elif _named(node) in PRIVATE:
            named.add(_named(node))
    return imported, named


def test_no_private_torchrl_name_in_the_package():
    found = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        imported, named = _uses(path.read_text())
        if imported | named:
            found[str(path.relative_to(PACKAGE))] = sorted(imported | named)
    assert found == {}


def test_the_check_sees_what_the_package_once_did():
    # The uses this test was written against (all removed): each must be caught.
    once = {
        "from torchrl.collectors.utils import _TrajectoryPool": "_TrajectoryPool",
        "self._record_stepped_frames(frames)": "_record_stepped_frames",
        "state = self._progress_state_dict()": "_progress_state_dict",
        "cursor = buffer._writer._cursor": "_writer",
        'if getattr(loss, "_version", None) != 1: pass': "_version",
        "self._batch_locked = True": "_batch_locked",
        "self._frames += frames": "_frames",  # BaseCollector's counter, read by its stats()
    }
    for code, name in once.items():
        imported, named = _uses(code)
        assert any(name in n for n in imported | named), code
    assert _uses("def _step(self, tensordict): pass") == (set(), set())  # a documented hook
