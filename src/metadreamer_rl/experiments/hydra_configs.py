"""The recipes' Hydra structured configs, generated from the library's config dataclasses.

Each recipe's schema is registered in Hydra's `ConfigStore` (`register_recipe_configs`), so a
recipe's YAML holds only what it changes and the hydra settings; every field of the library's
configs is a typed, documented-by-its-dataclass key that defaults to None, meaning "the
library's default for this family". A field added to a config dataclass is settable from the
command line with no YAML edit.

Variants are a config group (``variant=R8I8``; ``--help`` lists them): each option sets the
``variant`` name and what the variant is (the MetaDreamer recipe's ``data``, a `DataVariant`;
the encoder-decoder recipe's ``ablation``, model overrides), generated from the library's
``VARIANTS``. A variant of one's own is a YAML file in the recipe's ``variant/`` folder (or on
``hydra.searchpath``) that sets both under a new name.

The compare recipe's methods are a config group too, of which it selects several
(``methods=[PEARL-R8,MetaDreamer-R8I8]``): each option, named as in
`metadreamer_rl.experiments.comparison`, lands under ``methods.{name}`` and shows the algorithm
and variant the name stands for.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import asdict
from typing import Any, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, ListConfig, OmegaConf

from metadreamer_rl.algorithms import (
    EncoderDecoderConfig,
    MAMLConfig,
    MetaDreamerConfig,
    PEARLConfig,
    RecurrentSACConfig,
)
from metadreamer_rl.experiments import encoder_decoder, variants
from metadreamer_rl.experiments.baselines import BaselineRunConfig
from metadreamer_rl.experiments.comparison import comparison_runs, method_names, parse_method
from metadreamer_rl.experiments.encoder_decoder import EncoderDecoderRunConfig
from metadreamer_rl.experiments.metadreamer import MetaDreamerRunConfig

__all__ = [
    "COMPARE_OVERRIDES",
    "COMPARE_RECIPE",
    "ENCODER_DECODER_RECIPE",
    "METADREAMER_RECIPE",
    "METHOD_GROUP",
    "VARIANT_GROUP",
    "nullable_fields",
    "recipe_defaults",
    "register_recipe_configs",
    "set_fields",
]

ENCODER_DECODER_RECIPE = "encoder_decoder_recipe"
METADREAMER_RECIPE = "metadreamer_recipe"
COMPARE_RECIPE = "compare_recipe"
COMPARE_OVERRIDES = "compare_overrides"
"""The compare recipe's schema of per-method run-config fields (its ``overrides``)."""
_RECIPES = (ENCODER_DECODER_RECIPE, METADREAMER_RECIPE, COMPARE_RECIPE)
_SCALARS = (bool, int, float, str)
VARIANT_GROUP = "variant"
"""The config group of both single-run recipes' variants."""
METHOD_GROUP = "methods"
"""The compare recipe's config group of methods, several selected at once."""
# Top-level keys of both recipes, passed to `for_family` by name rather than through ``run``
# (the variant's definition, ``data`` or ``ablation``, comes with its group option).
_TOP_LEVEL = {"family", "variant", "seed", "device", "logger", "data", "ablation"}
# MetaDreamer loop fields its data variant sets (see VARIANTS).
_VARIANT_OWNED = {"sources", "oracle", "blind"}
# Run-config fields the compare recipe sets per run rather than through its overrides.
_PER_RUN = {"family", "variant", "seed", "method", "data"}


def nullable_fields(
    config_class: type,
    name: str,
    *,
    exclude: set[str] = frozenset(),
    groups: dict[str, type] | None = None,
) -> type:
    """A dataclass with ``config_class``'s fields (but ``exclude``), each None by default.

    Scalar fields keep their type (Hydra checks an override against it); the others (tuples,
    dicts) are ``Any``. ``groups``: fields that are nested schemas (e.g. a run's ``loop``).
    """
    hints = typing.get_type_hints(config_class)
    groups = groups or {}
    members = [
        (group, schema, dataclasses.field(default_factory=schema))
        for group, schema in groups.items()
    ]
    for config_field in dataclasses.fields(config_class):
        if config_field.name in exclude or config_field.name in groups:
            continue
        kind = hints[config_field.name]
        members.append(
            (
                config_field.name,
                Optional[kind] if kind in _SCALARS else Any,  # noqa: UP045 (Hydra reads Optional)
                dataclasses.field(default=None),
            )
        )
    return dataclasses.make_dataclass(name, members)


def _recipe(name: str, run_dir: str, variant: str, definition: str, **groups: type) -> type:
    """A recipe's schema: the run's top-level settings and one nullable group per config.

    ``definition`` names the key of the variant's definition, which its group option sets.
    """
    members = [
        ("family", str, dataclasses.field(default="navigation2d")),
        ("variant", str, dataclasses.field(default=variant)),
        (definition, Any, dataclasses.field(default=None)),
        ("seed", int, dataclasses.field(default=0)),
        ("device", str, dataclasses.field(default="cpu")),
        ("logger", str, dataclasses.field(default="csv")),
        ("progress", bool, dataclasses.field(default=True)),
        # Small networks: one thread is as fast, and two runs on 2 cores do not thrash.
        ("torch_threads", int, dataclasses.field(default=1)),
        ("run_dir", str, dataclasses.field(default=run_dir)),
    ]
    members += [
        (group, schema, dataclasses.field(default_factory=schema))
        for group, schema in groups.items()
    ]
    return dataclasses.make_dataclass(name, members)


def _store_methods(store: ConfigStore) -> None:
    """The compare recipe's `METHOD_GROUP`: one option per method name."""
    for name in method_names():
        algorithm, variant = parse_method(name)
        store.store(
            group=METHOD_GROUP,
            name=name,
            node={"algorithm": algorithm, "variant": variant},
            # Selected several at once, each option needs a key of its own.
            package=f"{METHOD_GROUP}.{name}",
        )


def _store_compare_overrides(store: ConfigStore, loop: type, model: type) -> None:
    """The compare recipe's ``overrides``: every run-config field of each method, None.

    Typed keys, so that ``overrides.pearl.algo.iterations=10`` is set as written (an untyped
    ``{}`` needs a leading ``+``) and a misspelt field is refused as the recipe composes.
    """
    baseline = {
        method: nullable_fields(
            BaselineRunConfig,
            f"{method.upper()}RunFields",
            exclude=_PER_RUN,
            groups={"algo": nullable_fields(config_class, f"{method.upper()}AlgoFields")},
        )
        for method, config_class in (
            ("pearl", PEARLConfig),
            ("maml", MAMLConfig),
            ("recurrent_sac", RecurrentSACConfig),
        )
    }
    metadreamer = nullable_fields(
        MetaDreamerRunConfig,
        "MetaDreamerComparisonFields",
        exclude=_PER_RUN,
        groups={"loop": loop, "model": model},
    )
    schema = dataclasses.make_dataclass(
        "ComparisonOverrides",
        [
            (method, fields, dataclasses.field(default_factory=fields))
            for method, fields in {"metadreamer": metadreamer, **baseline}.items()
        ],
    )
    store.store(name=COMPARE_OVERRIDES, node=schema, package="overrides")


def recipe_defaults(recipe: str, *arguments: Any) -> str:
    """YAML of the values a recipe's null fields take: the ``recipe_defaults`` resolver.

    Its ``--help`` footer calls it: the config dataclasses' defaults with the family's
    ``run_defaults`` and the variant's settings applied, as the run would resolve them. The
    single-run recipes pass ``family, variant`` and the variant's ``data`` / ``ablation``
    node; the compare recipe its ``families`` and ``methods`` (shown for the first family).
    """
    arguments = [
        OmegaConf.to_container(a) if isinstance(a, (DictConfig, ListConfig)) else a
        for a in arguments
    ]
    try:
        if recipe == COMPARE_RECIPE:
            families, methods = arguments
            runs = comparison_runs(families[:1], list(methods), [0], "runs")
            shown = {run.name: _resolved(run.config, flat=True) for run in runs}
        elif recipe == METADREAMER_RECIPE:
            family, variant, data = arguments
            config = MetaDreamerRunConfig.for_family(family, variant=variant, data=data)
            shown = _resolved(config)
        else:
            family, variant, ablation = arguments
            config = EncoderDecoderRunConfig.for_family(family, variant=variant, ablation=ablation)
            shown = _resolved(config)
    except (ValueError, KeyError) as error:
        return f"(no defaults for {arguments}: {error})"
    return OmegaConf.to_yaml(shown)


def _resolved(config: Any, *, flat: bool = False) -> dict[str, Any]:
    """A run config's settable fields with every default filled in, grouped as in a recipe.

    ``flat``: the run's own fields beside the groups, as the compare recipe's overrides hold
    them.
    """
    if isinstance(config, MetaDreamerRunConfig):
        loop = asdict(config.loop_config())
        groups = {
            "loop": {k: v for k, v in loop.items() if k not in _VARIANT_OWNED},
            "model": asdict(config.model_config()),
        }
    elif isinstance(config, BaselineRunConfig):
        groups = {"algo": asdict(config.algo_config())}
    else:
        groups = {"model": asdict(config.model_config())}
    fixed = _PER_RUN if flat else _TOP_LEVEL
    run = {
        f.name: getattr(config, f.name)
        for f in dataclasses.fields(config)
        if f.name not in fixed and f.name not in groups
    }
    return {**run, **groups} if flat else {"run": run, **groups}


def set_fields(values: Any) -> Any:
    """A composed config's values without the fields left None (nested dicts included)."""
    if not isinstance(values, dict):
        return values
    return {k: set_fields(v) for k, v in values.items() if v is not None}


def register_recipe_configs(recipe: str, store: ConfigStore | None = None) -> None:
    """Stores the config groups of ``recipe``, the recipe being composed.

    ``recipe`` is `COMPARE_RECIPE`, `ENCODER_DECODER_RECIPE` or `METADREAMER_RECIPE`.

    The compare recipe gets `METHOD_GROUP`. Each single-run recipe gets both single-run
    schemas and its own variants as `VARIANT_GROUP` (the two recipes share the group's name, so
    a process registers the variants of one).
    """
    if recipe not in _RECIPES:
        raise ValueError(f"recipe must be one of {_RECIPES}, got {recipe!r}")
    store = store or ConfigStore.instance()
    OmegaConf.register_new_resolver("recipe_defaults", recipe_defaults, replace=True)
    loop = nullable_fields(MetaDreamerConfig, "MetaDreamerLoopFields", exclude=_VARIANT_OWNED)
    model = nullable_fields(EncoderDecoderConfig, "EncoderDecoderModelFields")
    if recipe == COMPARE_RECIPE:
        _store_methods(store)
        _store_compare_overrides(store, loop, model)
        return
    encoder_decoder_run = nullable_fields(
        EncoderDecoderRunConfig, "EncoderDecoderRunFields", exclude=_TOP_LEVEL | {"model"}
    )
    metadreamer_run = nullable_fields(
        MetaDreamerRunConfig, "MetaDreamerRunFields", exclude=_TOP_LEVEL | {"loop", "model"}
    )
    store.store(
        name=ENCODER_DECODER_RECIPE,
        node=_recipe(
            "EncoderDecoderRecipe",
            "runs/encoder_decoder/${family}__${variant}__${seed}",
            "metadreamer",
            "ablation",
            run=encoder_decoder_run,
            model=model,
        ),
    )
    store.store(
        name=METADREAMER_RECIPE,
        node=_recipe(
            "MetaDreamerRecipe",
            "runs/metadreamer/${family}__${variant}__${seed}",
            "R8",
            "data",
            run=metadreamer_run,
            loop=loop,
            model=model,
        ),
    )
    # The recipe's config directory adds the options of its own ``variant/`` files.
    if recipe == ENCODER_DECODER_RECIPE:
        options = {name: {"ablation": dict(v)} for name, v in encoder_decoder.VARIANTS.items()}
    else:
        options = {name: {"data": v.to_dict()} for name, v in variants.VARIANTS.items()}
    for name, definition in options.items():
        store.store(
            group=VARIANT_GROUP,
            name=name,
            node={"variant": name, **definition},
            package="_global_",
        )
