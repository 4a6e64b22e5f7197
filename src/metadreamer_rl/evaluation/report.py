"""Moved: the report command is ``python -m metadreamer_rl.reports`` (the application layer)."""

raise ImportError(
    "metadreamer_rl.evaluation.report moved to metadreamer_rl.reports: run "
    "`python -m metadreamer_rl.reports table1|policy|compare|outcomes ...` (same arguments)"
)
