"""The point robot's run defaults (`MetaEnv.run_defaults`): oyster's ``point-robot.json``.

PEARL gets oyster's point-robot settings, since the family exists to validate PEARL against
its authors' code: 200 initial, 200 prior-z and 200 extra posterior-z steps per task (10
episodes of 20 steps each), 1000 updates an iteration, reward scale 100, discount 0.99, and 3
meta-test episodes (``num_steps_per_eval`` 60). The one departure kept from the library's
PEARL defaults is the RL batch, 16 transitions per task rather than 256 (see `PEARLConfig`;
`docs/oyster_reference.md` runs both batches beside oyster's own code).
"""

RUN_DEFAULTS = {
    "metadreamer": {"loop": {"eval_episodes": 3}},
    "pearl": {
        "initial_episodes": 10,
        "prior_episodes": 10,
        "extra_posterior_episodes": 10,
        "train_steps_per_iteration": 1000,
        "reward_scale": 100.0,
        "gamma": 0.99,
        "eval_episodes": 3,
    },
}
