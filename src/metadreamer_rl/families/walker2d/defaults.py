"""Walker-2D's tuned run defaults (`MetaEnv.run_defaults`), each with its reason."""

RUN_DEFAULTS = {
    # The paper's decoder is a plain network for this family.
    "encoder_decoder": {"model": {"physics": False}},
    # A checkpoint holds the replay buffers (hundreds of MB for 1000-step episodes) and was
    # written after every iteration of 30-120 s; every 5th bounds the loss the same way (at
    # most one interval) at a fifth of the writes.
    "metadreamer": {"checkpoint_every": 5},
}
