"""The paper's reference numbers, printed beside the measured ones: Table 1 and the ablations."""

from __future__ import annotations

from typing import NamedTuple

__all__ = [
    "ABLATIONS",
    "ABLATION_FAMILY",
    "METRICS",
    "PAPER_ABLATION",
    "PAPER_TABLE1",
    "PROFILES_FAMILY",
    "Reported",
]

ABLATION_FAMILY = "navigation2d"
"""The family of the paper's ablation table (its appendix)."""
PROFILES_FAMILY = "highway_merge_v0"
"""The family of the paper's interpolated-tasks figure (the rear vehicle's acceleration)."""

METRICS = (
    "disentanglement_score",
    "intra_cluster_variance",
    "reconstruction_error",
    "sfi_error",
    "sci_error",
)
"""The five encoder-decoder metrics, in the paper's column order."""


class Reported(NamedTuple):
    """One number as the paper reports it: a mean, and a std where it gives one."""

    mean: float
    std: float | None = None


def _row(*values: Reported | None) -> dict[str, Reported | None]:
    return dict(zip(METRICS, values, strict=True))


PAPER_TABLE1: dict[str, dict[str, Reported | None]] = {
    "navigation2d": _row(
        Reported(0.984, 0.005),
        Reported(0.27, 0.15),
        Reported(0.11, 0.06),
        Reported(0.13, 0.05),
        Reported(0.36, 0.14),
    ),
    "cartpole": _row(
        Reported(0.963, 0.007),
        Reported(0.31, 0.23),
        Reported(0.13, 0.14),
        None,
        Reported(0.53, 0.21),
    ),
    # Footnote [2]: the paper's Walker-2D SFI is on v_goal only (gravity not speculated).
    "walker2d": _row(
        Reported(0.907, 0.047),
        Reported(0.41, 0.17),
        Reported(1.22, 0.17),
        Reported(0.25, 0.14),
        Reported(0.44, 0.18),
    ),
    "pick_place": _row(
        Reported(0.934, 0.053),
        Reported(0.38, 0.22),
        Reported(1.09, 0.08),
        Reported(0.31, 0.20),
        Reported(0.72, 0.25),
    ),
}
"""Table 1 of the paper per family (None where it reports none; it has no highway rows)."""

PAPER_ABLATION: dict[str, dict[str, Reported | None]] = {
    variant: _row(*(Reported(v) for v in values))
    for variant, values in {
        "metadreamer": (0.983, 0.36, 0.08, 0.41, 0.47),
        "beta1": (0.431, 1.91, 0.053, 0.27, 1.68),
        "no_physics": (0.922, 0.72, 1.024, 0.73, 0.95),
        "mlp_encoder": (0.943, 0.38, 0.10, 0.62, 0.73),
        "attention_encoder": (0.937, 0.40, 0.09, 0.42, 0.43),
        "no_intra": (0.927, 0.73, 0.08, 0.48, 0.71),
        "no_inter": (0.724, 0.41, 0.24, 0.42, 0.45),
        "no_cluster": (0.680, 0.84, 0.21, 0.51, 0.76),
    }.items()
}
"""The paper's ablation table (Navigation-2D rows of its appendix; means only)."""

ABLATIONS = tuple(PAPER_ABLATION)
"""The ablation variants, in the paper's row order."""
