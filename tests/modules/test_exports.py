"""The pieces a TorchRL pipeline composes are importable from their package, not its files."""

from __future__ import annotations

import pytest

import metadreamer_rl.collectors
import metadreamer_rl.modules
from metadreamer_rl.modules import actor_critic, encoders, latent

PUBLIC = [
    (metadreamer_rl.modules, encoders, "GRUContextEncoder"),
    (metadreamer_rl.modules, encoders, "ProductOfGaussiansEncoder"),
    (metadreamer_rl.modules, encoders, "AttentionContextEncoder"),
    (metadreamer_rl.modules, actor_critic, "DetachLatent"),
    (metadreamer_rl.modules, actor_critic, "POLICY_LATENT"),
    (metadreamer_rl.modules, latent, "LatentContext"),
    (metadreamer_rl.modules, latent, "OnlinePosterior"),
    (metadreamer_rl.modules, latent, "OracleLatent"),
    (metadreamer_rl.collectors, latent, "OnlinePosterior"),
]


@pytest.mark.parametrize(("package", "module", "name"), PUBLIC)
def test_exported_from_its_package(package, module, name):
    assert name in package.__all__
    assert getattr(package, name) is getattr(module, name)


@pytest.mark.parametrize("package", [metadreamer_rl.modules, metadreamer_rl.collectors])
def test_all_names_exist(package):
    assert all(hasattr(package, name) for name in package.__all__)
