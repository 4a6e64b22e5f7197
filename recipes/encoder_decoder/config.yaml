# Encoder-decoder training and evaluation (paper section 4.1/4.3, Table 1 and the ablations).
#   python recipes/encoder_decoder/train.py family=cartpole variant=no_physics seed=1
#   python recipes/encoder_decoder/train.py run.num_steps=500 model.beta=1 logger=wandb
# Rerunning the same command resumes from the run directory's checkpoint.
# null means "the library's default for this family" (metadreamer_rl.experiments.encoder_decoder).

family: navigation2d        # navigation2d | cartpole | highway_merge_v0 | highway_merge_v1
variant: metadreamer        # metadreamer | beta1 | no_physics | mlp_encoder | attention_encoder | no_intra | no_inter | no_cluster
seed: 0
device: cpu
logger: csv                 # csv | wandb (offline) | none
progress: true
# Small networks: one thread is as fast, and two runs side by side on 2 cores do not thrash.
torch_threads: 1
run_dir: runs/encoder_decoder/${family}__${variant}__${seed}

run:                        # fields of EncoderDecoderRunConfig
  num_train_tasks: null
  rollouts_per_task: null
  exploration: null         # random | ou
  num_steps: null
  checkpoint_every: null
  log_every: null
  evaluation: null          # e.g. {num_train_batches: 100}

model:                      # fields of EncoderDecoderConfig (the variant's overrides apply last)
  latent_dim: null
  encoder: null             # gru | mlp | attention
  physics: null
  physics_reward: null      # the family's reward form with its task parameters read from z
  alpha_imagined: null      # weight of the encoder's imagined-context term (0: the paper's)
  imagined_extrapolation: null  # how far past two real tasks its targets reach (0: between)
  beta: null
  alpha_transition: null
  alpha_reward: null
  alpha_intra: null
  alpha_inter: null
  sigma: null
  lr: null
  context_length: null
  fit_terminal_transitions: null

hydra:
  run:
    dir: ${run_dir}/hydra
  output_subdir: null
  job:
    chdir: false
