"""A family's declared run defaults and analysis module, as the experiments read them."""

from __future__ import annotations

import pytest

from metadreamer_rl.experiments import EncoderDecoderRunConfig
from metadreamer_rl.experiments.baselines import BaselineRunConfig
from metadreamer_rl.experiments.family_hooks import (
    RUN_KINDS,
    family_analysis,
    family_run_defaults,
)
from metadreamer_rl.experiments.metadreamer import MetaDreamerRunConfig
from metadreamer_rl.families import ENV_CLASSES, Navigation2DEnv


@pytest.mark.parametrize("family", sorted(ENV_CLASSES))
def test_every_family_declares_only_known_run_kinds_whose_fields_build_configs(family):
    assert set(ENV_CLASSES[family].run_defaults) <= set(RUN_KINDS)
    EncoderDecoderRunConfig.for_family(family)  # each validates its fields
    MetaDreamerRunConfig.for_family(family)
    for method in ("pearl", "maml"):
        BaselineRunConfig.for_family(method, family)


# What the experiments call on an analysis module, where it defines them.
HOOKS = ("encoder_decoder_figures", "encoder_decoder_metrics", "episode_metrics")


@pytest.mark.parametrize("family", sorted(ENV_CLASSES))
def test_a_declared_analysis_module_imports_and_has_a_hook(family):
    analysis = family_analysis(family)
    if ENV_CLASSES[family].analysis is None:
        assert analysis is None
    else:
        hooks = [getattr(analysis, name) for name in HOOKS if hasattr(analysis, name)]
        assert hooks, f"{family}'s analysis module defines none of {HOOKS}"
        assert all(callable(hook) for hook in hooks)


def test_the_family_s_defaults_come_back_as_a_copy():
    defaults = family_run_defaults("navigation2d", "metadreamer")
    assert defaults == Navigation2DEnv.run_defaults["metadreamer"]
    defaults["loop"]["label_encoder_tau"] = -1.0
    assert Navigation2DEnv.run_defaults["metadreamer"]["loop"]["label_encoder_tau"] == 0.2
    assert family_run_defaults("cartpole", "pearl") == {}


def test_an_unknown_kind_is_named(monkeypatch):
    with pytest.raises(ValueError, match="unknown run kind 'sac'"):
        family_run_defaults("navigation2d", "sac")
    monkeypatch.setattr(Navigation2DEnv, "run_defaults", {"pearll": {}})
    with pytest.raises(
        ValueError, match=r"Navigation2DEnv.run_defaults has unknown run kinds \['pearll'\]"
    ):
        family_run_defaults("navigation2d", "pearl")


def test_top_level_metadreamer_defaults_apply_and_arguments_override_them(monkeypatch):
    declared = {"metadreamer": {"checkpoint_every": 3, "loop": {"label_encoder_tau": 0.5}}}
    monkeypatch.setattr(Navigation2DEnv, "run_defaults", declared)
    config = MetaDreamerRunConfig.for_family("navigation2d")
    assert config.checkpoint_every == 3  # was dropped: only "loop" was read
    assert config.loop["label_encoder_tau"] == 0.5
    assert MetaDreamerRunConfig.for_family("navigation2d", checkpoint_every=7).checkpoint_every == 7
    assert MetaDreamerRunConfig.for_family("walker2d").checkpoint_every == 5  # its own default
