"""CartPole's tuned run defaults (`MetaEnv.run_defaults`), each with its reason."""

RUN_DEFAULTS = {
    # The task effects are small velocity changes, so the state error needs a large weight to
    # be worth the KL of encoding them (1e4 brings gravity in, 30 encodes force only).
    "encoder_decoder": {"model": {"alpha_transition": 1e4, "alpha_inter": 1.0}},
}
