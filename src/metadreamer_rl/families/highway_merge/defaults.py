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

# v0 on top of RUN_DEFAULTS. From raw tuples the encoder learned p poorly, and the reward
# error (tens squared, fitted from the latent) shaped the latent into a code of each window's
# rewards rather than of its task: the per-window spread of the latent came out close to the
# per-task spread. The rear vehicle's response statistics per tuple (`context_features`) and a
# reward model that reads a detached latent (`reward_trains_latent`) leave p to the
# next-state error. The decoder then still shrank the rear vehicle's answer towards zero at
# the ends of p's range: the KL term, at a quarter of its weight against every other term,
# lets it go. That is written here as every other weight (and the gradient clip) times 4 at
# the paper's beta = 4, which Adam follows as it would beta = 1 with the others unchanged (up
# to its epsilon and rounding), so that the beta = 1 ablation still changes beta alone. The SFI
# and rear-acceleration errors with each step are in the commit message that set these.
_V0_WEIGHT_SCALE = 4.0
_V0_MODEL = {
    **RUN_DEFAULTS["encoder_decoder"]["model"],
    "context_features": True,
    "reward_trains_latent": False,
    "alpha_transition": _V0_WEIGHT_SCALE * 1000.0,
    "alpha_reward": _V0_WEIGHT_SCALE * 1.0,
    "alpha_intra": _V0_WEIGHT_SCALE * 10.0,
    "alpha_inter": _V0_WEIGHT_SCALE * 50.0,
    "grad_clip": _V0_WEIGHT_SCALE * 10.0,
}
V0_RUN_DEFAULTS = {**RUN_DEFAULTS, "encoder_decoder": {"model": _V0_MODEL}}
