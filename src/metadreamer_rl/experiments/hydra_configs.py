"""The recipes' Hydra structured configs, generated from the library's config dataclasses.

Each recipe's schema is registered in Hydra's `ConfigStore` (`register_recipe_configs`), so a
recipe's YAML holds only what it changes and the hydra settings; every field of the library's
configs is a typed, documented-by-its-dataclass key that defaults to None, meaning "the
library's default for this family". A field added to a config dataclass is settable from the
command line with no YAML edit.
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Any, Optional

from hydra.core.config_store import ConfigStore

from metadreamer_rl.algorithms import EncoderDecoderConfig, MetaDreamerConfig
from metadreamer_rl.experiments.encoder_decoder import EncoderDecoderRunConfig
from metadreamer_rl.experiments.metadreamer import MetaDreamerRunConfig

__all__ = [
    "ENCODER_DECODER_RECIPE",
    "METADREAMER_RECIPE",
    "nullable_fields",
    "register_recipe_configs",
]

ENCODER_DECODER_RECIPE = "encoder_decoder_recipe"
METADREAMER_RECIPE = "metadreamer_recipe"
_SCALARS = (bool, int, float, str)
# Top-level keys of both recipes, passed to `for_family` by name rather than through ``run``.
_TOP_LEVEL = {"family", "variant", "seed", "device", "logger"}
# MetaDreamer loop fields its data variant sets (see VARIANTS).
_VARIANT_OWNED = {"sources", "oracle", "blind"}


def nullable_fields(config_class: type, name: str, *, exclude: set[str] = frozenset()) -> type:
    """A dataclass with ``config_class``'s fields (but ``exclude``), each None by default.

    Scalar fields keep their type (Hydra checks an override against it); the others (tuples,
    dicts) are ``Any``.
    """
    hints = typing.get_type_hints(config_class)
    members = []
    for config_field in dataclasses.fields(config_class):
        if config_field.name in exclude:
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


def _recipe(name: str, run_dir: str, variant: str, **groups: type) -> type:
    """A recipe's schema: the run's top-level settings and one nullable group per config."""
    members = [
        ("family", str, dataclasses.field(default="navigation2d")),
        ("variant", str, dataclasses.field(default=variant)),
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


def register_recipe_configs(store: ConfigStore | None = None) -> None:
    """Stores both recipes' schemas (`ENCODER_DECODER_RECIPE`, `METADREAMER_RECIPE`)."""
    store = store or ConfigStore.instance()
    encoder_decoder_run = nullable_fields(
        EncoderDecoderRunConfig, "EncoderDecoderRunFields", exclude=_TOP_LEVEL | {"model"}
    )
    metadreamer_run = nullable_fields(
        MetaDreamerRunConfig, "MetaDreamerRunFields", exclude=_TOP_LEVEL | {"loop", "model"}
    )
    loop = nullable_fields(MetaDreamerConfig, "MetaDreamerLoopFields", exclude=_VARIANT_OWNED)
    model = nullable_fields(EncoderDecoderConfig, "EncoderDecoderModelFields")
    store.store(
        name=ENCODER_DECODER_RECIPE,
        node=_recipe(
            "EncoderDecoderRecipe",
            "runs/encoder_decoder/${family}__${variant}__${seed}",
            "metadreamer",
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
            run=metadreamer_run,
            loop=loop,
            model=model,
        ),
    )
