"""``python -m metadreamer_rl.reports``: see `metadreamer_rl.reports`."""

from metadreamer_rl.reports.cli import main

main()
