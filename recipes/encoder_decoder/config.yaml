# Encoder-decoder training and evaluation (paper section 4.1/4.3, Table 1 and the ablations).
#   python recipes/encoder_decoder/train.py family=cartpole variant=no_physics seed=1
#   python recipes/encoder_decoder/train.py run.num_steps=500 model.beta=1 logger=wandb
# Rerunning the same command resumes from the run directory's checkpoint.
#
# The schema is registered from the library's configs (metadreamer_rl.experiments.hydra_configs):
#   family, seed, device, logger (csv | wandb | none), progress, torch_threads, run_dir;
#   variant  a config group (`--help` lists it: metadreamer | beta1 | no_physics | mlp_encoder |
#            attention_encoder | no_intra | no_inter | no_cluster); each option sets the name and
#            `ablation`, the model fields it overrides. A variant of your own is a file
#            variant/NAME.yaml here: "# @package _global_", then "variant: NAME" and
#            "ablation: {beta: 2.0}";
#   run.*   every field of EncoderDecoderRunConfig (num_steps, num_train_tasks, exploration, ...);
#   model.* every field of EncoderDecoderConfig (beta, latent_dim, physics, ...).
# A field left at null takes the library's default for the family (its run_defaults included);
# this file holds only what the recipe changes.

defaults:
  - encoder_decoder_recipe
  - variant: metadreamer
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
      ${recipe_defaults:encoder_decoder_recipe,${family},${variant},${ablation}}
      Powered by Hydra (https://hydra.cc)
      Use --hydra-help to view Hydra specific help
