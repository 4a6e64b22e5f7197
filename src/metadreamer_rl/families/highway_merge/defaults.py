"""Highway-Merging's tuned run defaults (`MetaEnv.run_defaults`, v0 and v1), with reasons."""

RUN_DEFAULTS = {
    # A crash stops the vehicles (see ContextVAELoss); fitting those jumps saturated every
    # predicted acceleration at the bound. The rewards (+20 bonus, -50 crash) are far larger
    # than the normalised states: at alpha_R = 30 the reward error drowned the next-state error
    # (a transition error several times that at alpha_R = 1).
    # The reward model reads the predicted next state, and the reward error (tens squared)
    # would otherwise shape the predicted vehicles to suit it: the decoder then missed even the
    # ego's commanded acceleration (the rear_acc_error and ego_acc_error of Table 1's family
    # metrics; measured before and after in the commit that set this).
    "encoder_decoder": {
        "model": {
            "fit_terminal_transitions": False,
            "alpha_reward": 1.0,
            "reward_trains_transition": False,
            # The rear vehicle's answer to the ego (v0's p) is a small part of the next-state
            # error; at the library's alpha_T the KL term outweighed encoding it (the
            # rear-acceleration error with alpha_T = 30, 300 and 3000 is in this setting's
            # commit message).
            "alpha_transition": 300.0,
        }
    },
    # Rewards are tens per decision, oyster's about one: scale 1 keeps the entropy term from
    # vanishing against them.
    "pearl": {"reward_scale": 1.0},
}

# v0's "random" exploration (`MetaEnv.exploration_action_weights`, in `ACTION_NAMES` order:
# idle, lane_left, lane_right, accelerate, decelerate). The rear vehicle shows p only while the
# ego is still on the merging lane in front of it (a_rear = p * a_ego); uniform actions change
# lane at every fifth decision and so merge within a few, which leaves p in under half the
# transitions. Rare lane changes keep the ego there, and its speed changes (the p-revealing
# actions) make up most of the rest. The encoder-decoder metrics with either are in the commit
# message that set these.
V0_EXPLORATION_ACTION_WEIGHTS = (0.3, 0.03, 0.07, 0.3, 0.3)
