"""Walker-2D's tuned run defaults (`MetaEnv.run_defaults`), each with its reason."""

RUN_DEFAULTS = {
    # The paper's decoder is a plain network for this family.
    "encoder_decoder": {"model": {"physics": False}},
    # A checkpoint holds the replay buffers (hundreds of MB for 1000-step episodes) and was
    # written after every iteration of 30-120 s; every 5th bounds the loss the same way (at
    # most one interval) at a fifth of the writes.
    # A falling walker's episodes are about 20 steps: the iteration's 64,000 real draws meet
    # tens of thousands of them once the replay is large, and labelling encodes each one's
    # prefix. Drawing from at most 2048 episodes keeps that cost flat (measured in
    # docs/benchmarks.md, labels at sample time).
    "metadreamer": {"checkpoint_every": 5, "loop": {"label_episodes": 2048}},
}
