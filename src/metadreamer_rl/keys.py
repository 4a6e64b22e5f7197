"""The tensordict keys the library reads and writes, defined once.

Every module imports its key names from here, so a key string is written in exactly one place.
"""

from __future__ import annotations

# Standard TorchRL keys (spelled as TorchRL spells them).
OBSERVATION = "observation"
ACTION = "action"
REWARD = "reward"
DONE = "done"
TERMINATED = "terminated"
TRUNCATED = "truncated"
NEXT = "next"
RESET = "_reset"
IS_INIT = "is_init"  # set by TorchRL's InitTracker at an episode's first step

# Bookkeeping carried by every meta-environment tensordict. These never reach the policy or the
# encoder: they exist for metrics (ground truth) and for per-task replay sampling.
FACTORS = "factors"
TASK_ID = "task_id"
STEP_COUNT = "step_count"

# Latent task context produced by the context encoders.
LATENT = "latent"
LATENT_LOC = (LATENT, "loc")
LATENT_SCALE = (LATENT, "scale")
LATENT_SAMPLE = (LATENT, "sample")
# What a context encoder reads of a transition: (s, a, r, s').
CONTEXT = (OBSERVATION, ACTION, (NEXT, REWARD), (NEXT, OBSERVATION))

# The detached copy of the latent that actors and critics read, kept apart from the encoder's
# sample so that policy losses never touch the encoder's graph.
POLICY_LATENT = (LATENT, "policy_input")

# The transition just stepped, carried into the next step's input so that a policy-side
# posterior in a worker process can add it to its context (`collectors.real_workers`).
LAST_TRANSITION = "last_transition"

# Which data source produced a transition: real (R), imagined-real (IR) or imaginary (I).
SOURCE = "source"

# Decoder outputs: the predicted next observation and reward of a transition.
PREDICTION = "prediction"
PREDICTED_NEXT_OBSERVATION = (PREDICTION, "next_observation")
PREDICTED_REWARD = (PREDICTION, "reward")
