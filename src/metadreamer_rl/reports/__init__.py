"""The application layer: the report command that runs the paper's tables into docs/results.*.

    python -m metadreamer_rl.reports table1 --families navigation2d cartpole --seeds 3
    python -m metadreamer_rl.reports policy --families navigation2d cartpole --seeds 3
    python -m metadreamer_rl.reports compare --families navigation2d cartpole --seeds 3
    python -m metadreamer_rl.reports outcomes

Every number in docs/results.md comes from docs/results.json (`store`), one record per
(table, family, seed, variant, metric), and each section names the command that produced it.
Runs are resumable: rerunning the command reuses finished runs and resumes interrupted ones.
One module per section: `table1` (Table 1, the ablations, Highway-Merging-v0's profiles),
`policy` (the meta-policy), `comparison` (data efficiency); `paper` holds the paper's numbers,
`render` assembles the markdown and `cli` the command.
"""

from metadreamer_rl.reports.cli import main
from metadreamer_rl.reports.paper import METRICS
from metadreamer_rl.reports.render import render_markdown

__all__ = ["METRICS", "main", "render_markdown"]
