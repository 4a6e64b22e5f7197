"""``python -m metadreamer_rl.reports``: see `metadreamer_rl.reports`."""

from metadreamer_rl.experiments.runner import exit_on_interrupt
from metadreamer_rl.reports.cli import main

with exit_on_interrupt():
    main()
