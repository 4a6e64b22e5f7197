# MetaDreamer meta-training and meta-test of one family, data variant and seed (paper section 4.2).
#   python recipes/metadreamer/train.py family=cartpole variant=R8I8 seed=1
#   python recipes/metadreamer/train.py loop.iterations=10 loop.alpha_pi=0.5 logger=wandb
# Rerunning the same command resumes from the run directory's checkpoint (or, once finished,
# prints its metrics).
#
# The schema is registered from the library's configs (metadreamer_rl.experiments.hydra_configs):
#   family, seed, device, logger (csv | wandb | none), progress, torch_threads, run_dir;
#   variant  a config group (`--help` lists it: R8 | R16 | R8IR8 | R8I8 | R16I8 | R8I8s | R8x |
#            R16x | R8IR8x | R8I8x | oracle | blind; metadreamer_rl.experiments.variants); each
#            option sets the name and `data`, what the variant is (a DataVariant). A variant of
#            your own is a file variant/NAME.yaml here: "# @package _global_", then
#            "variant: NAME" and "data: {train_grid: [2, 2], sources: [R, I]}";
#   run.*   eval_every, checkpoint_every (MetaDreamerRunConfig);
#   loop.*  every field of MetaDreamerConfig but those the variant sets (sources, oracle, blind);
#   model.* every field of EncoderDecoderConfig.
# A field left at null takes the library's default for the family: the config dataclass's,
# then the family's own run_defaults (its folder's defaults.py); a MetaDreamer run also trains
# its posteriors on short prefixes (metadreamer_rl.experiments.metadreamer.POLICY_MODEL_DEFAULTS).
# This file holds only what the recipe changes.

defaults:
  - metadreamer_recipe
  - variant: R8
  - _self_

hydra:
  run:
    dir: ${run_dir}/hydra
  output_subdir: null
  job:
    chdir: false
  help:
    # --help ends with what every null above stands for, for the chosen family and variant.
    footer: |
      == The defaults: what each null above takes for family=${family}, variant=${variant} ==
      ${recipe_defaults:metadreamer_recipe,${family},${variant},${data}}
      Powered by Hydra (https://hydra.cc)
      Use --hydra-help to view Hydra specific help
