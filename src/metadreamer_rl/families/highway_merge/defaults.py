"""Highway-Merging's tuned run defaults (`MetaEnv.run_defaults`, v0 and v1), with reasons."""

RUN_DEFAULTS = {
    # A crash stops the vehicles (see ContextVAELoss); fitting those jumps saturated every
    # predicted acceleration at the bound. The rewards (+20 bonus, -50 crash) are far larger
    # than the normalised states: at alpha_R = 30 the reward error drowned the next-state error
    # (seed 0, 3000 steps: transition error 2.1 against 0.25 at alpha_R = 1).
    "encoder_decoder": {"model": {"fit_terminal_transitions": False, "alpha_reward": 1.0}},
    # Rewards are tens per decision, oyster's about one: scale 1 keeps the entropy term from
    # vanishing against them.
    "pearl": {"reward_scale": 1.0},
}
