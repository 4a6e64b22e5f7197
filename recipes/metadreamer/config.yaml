# MetaDreamer meta-training and meta-test of one family, data variant and seed (paper section 4.2).
#   python recipes/metadreamer/train.py family=cartpole variant=R8I8 seed=1
#   python recipes/metadreamer/train.py loop.iterations=10 loop.alpha_pi=0.5 logger=wandb
# Rerunning the same command resumes from the run directory's checkpoint (or, once finished,
# prints its metrics). null means "the library's default for this family"
# (metadreamer_rl.experiments.metadreamer.MODEL_DEFAULTS, then the family's own
# run_defaults, kept in its folder's defaults.py).

family: navigation2d        # navigation2d | cartpole | highway_merge_v0 | highway_merge_v1 | walker2d | pick_place
variant: R8                 # R8 | R16 | R8IR8 | R8I8 | R16I8 | R8I8s | R8x | R16x | R8IR8x | R8I8x | oracle | blind (see VARIANTS)
seed: 0
device: cpu
logger: csv                 # csv | wandb (offline) | none
progress: true
# Small networks: one thread is as fast, and two runs side by side on 2 cores do not thrash.
torch_threads: 1
run_dir: runs/metadreamer/${family}__${variant}__${seed}

run:                        # fields of MetaDreamerRunConfig
  eval_every: null          # iterations between learning-curve points
  checkpoint_every: null    # iterations between checkpoints

loop:                       # fields of MetaDreamerConfig (sources, oracle, blind come from the variant)
  iterations: null
  initial_episodes: null
  episodes_per_iteration: null
  encoder_pretrain_steps: null
  encoder_steps_per_iteration: null
  policy_updates_per_iteration: null
  batch_size: null
  posterior_windows: null
  real_latent: null         # online | task | mean | sample
  protocol: null            # online | explore_exploit (meta-test's, reproduced by collection)
  exploration: null         # policy | random: how explore_exploit explores
  label_explored: null
  relabel: null
  label_encoder_tau: null   # 1: the trained encoder labels; smaller: a slow label encoder
  fresh_imagination: null
  imagined_rollouts_per_task: null
  num_imaginary_tasks: null
  imaginary_kinds: null     # e.g. [hybrid, interpolated, recombined]
  imagination_horizon: null
  interpolation_density: null
  interpolation_noise: null
  interpolation_tolerance: null
  active_kl_threshold: null
  imagined_capacity: null
  alpha_pr: null
  alpha_pi: null
  hidden_dim: null
  num_layers: null
  lr: null
  gamma: null
  tau: null
  alpha_init: null

model:                      # fields of EncoderDecoderConfig
  latent_dim: null
  encoder: null             # gru | mlp | attention
  encoder_hidden_dim: null
  decoder_hidden_dim: null
  physics: null
  physics_reward: null      # the family's reward form with its task parameters read from z
  alpha_imagined: null      # weight of the encoder's imagined-context term (0: the paper's)
  imagined_extrapolation: null  # how far past two real tasks its targets reach (0: between)
  beta: null
  beta_warmup_steps: null
  alpha_transition: null
  alpha_reward: null
  alpha_intra: null
  alpha_inter: null
  sigma: null
  lr: null
  grad_clip: null
  context_length: null
  windows_per_task: null
  tasks_per_batch: null
  min_context_length: null  # null is the default (4); the recipe cannot set None
  fit_terminal_transitions: null  # false on Highway-Merging: a crash's stop is no kinematics

hydra:
  run:
    dir: ${run_dir}/hydra
  output_subdir: null
  job:
    chdir: false
