"""Navigation-2D's tuned run defaults (`MetaEnv.run_defaults`), each with its reason."""

RUN_DEFAULTS = {
    # Uniform random exploration (the run default) suits Navigation-2D: its jittery paths pin the
    # goal down better than the straighter "ou" paths, along which a goal and its mirror image
    # give the same rewards.
    "encoder_decoder": {},
    "metadreamer": {
        # The encoder, trained on 8 goals' few episodes, memorises their trajectories
        # (measured in commit 862f771's message). It learns the tasks between the real ones
        # from its decoder's imagination (`alpha_imagined`), which needs a decoder whose rewards
        # are right between the real tasks: the physics-informed reward (the goal distance, the
        # goal read from z). The plain reward network's imagined rewards mislead it (the more so
        # the larger `alpha_imagined`). Pretraining is long enough for that encoder to settle;
        # the policy reads z from a slow label encoder so that the later updates do not pull
        # its inputs away.
        "loop": {
            "label_encoder_tau": 0.2,
            "encoder_pretrain_steps": 4000,
            "encoder_steps_per_iteration": 50,
        },
        "model": {"physics_reward": True, "alpha_imagined": 200.0},
    },
    # oyster's point-robot reward scale: with -distance rewards the default 5 let the KL wash z
    # out (posterior scale ~0.7, no adaptation after 4000 updates).
    "pearl": {"reward_scale": 100.0},
}
