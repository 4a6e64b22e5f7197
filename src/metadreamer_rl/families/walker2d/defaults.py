"""Walker-2D's tuned run defaults (`MetaEnv.run_defaults`), each with its reason."""

RUN_DEFAULTS = {
    # The paper's decoder is a plain network for this family.
    "encoder_decoder": {"model": {"physics": False}},
}
