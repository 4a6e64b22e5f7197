"""Navigation-2D's tuned run defaults (`MetaEnv.run_defaults`), each with its reason."""

RUN_DEFAULTS = {
    # Uniform random exploration (the run default) suits Navigation-2D: its jittery paths pin the
    # goal down better than the straighter "ou" paths, along which a goal and its mirror image
    # give the same rewards.
    "encoder_decoder": {},
    "metadreamer": {
        # The encoder, trained on 8 goals' few episodes, memorises their trajectories
        # (measured in commit 862f771's message). It learns the tasks between the real ones
        # from its decoder's imagination (`alpha_imagined`; the library's MetaDreamer runs
        # default to a small weight of it since it helped a second family, see
        # `POLICY_MODEL_DEFAULTS`). Here a large weight pays, since the physics-informed
        # reward (the goal distance, the goal read from z), a reward form this family knows,
        # makes the imagined rewards right between the real tasks; a plain reward network's
        # mislead the encoder the more, the larger the weight. With it, pretraining is long
        # and the policy reads z from a slow label encoder so that the later updates do not
        # pull its inputs away. Neither of those two is the library's: on the polar-goal test
        # family (goals by bearing and distance, no reward model) they made R8I8x worse, on
        # the steer-gain one (dynamics by task) they did not help (measured in the commit
        # message that sorted these settings).
        "loop": {"label_encoder_tau": 0.2, "encoder_pretrain_steps": 4000},
        "model": {"physics_reward": True, "alpha_imagined": 200.0},
    },
    # oyster's point-robot reward scale: with -distance rewards the default 5 let the KL wash z
    # out (posterior scale ~0.7, no adaptation after 4000 updates).
    "pearl": {"reward_scale": 100.0},
}
