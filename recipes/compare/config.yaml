# MetaDreamer against PEARL and MAML on the same real tasks, seeds and held-out tasks
# (paper section 5.3): learning curves on one plot and the real transitions each method needs
# to reach a threshold return, with its ratio to PEARL.
#   python recipes/compare/train.py                                  # Navigation-2D, 3 seeds
#   python recipes/compare/train.py families=[cartpole] seeds=[0] jobs=2
#   python recipes/compare/train.py overrides.pearl.algo.iterations=10   # a shorter PEARL
# Rerunning the same command reuses finished runs and resumes interrupted ones (each run
# checkpoints every iteration).
#
# methods  a config group of which the comparison selects several (`--help` lists them):
#          "{MetaDreamer|PEARL|MAML|RecurrentSAC}-{variant}", MetaDreamer with each data variant of
#          metadreamer_rl.experiments.variants.VARIANTS, the baselines with R8 and R16; each
#          option shows under methods.NAME the algorithm and variant it stands for.
#            python recipes/compare/train.py methods=[PEARL-R8,MetaDreamer-R8I8]

defaults:
  - methods: [PEARL-R8, PEARL-R16, MetaDreamer-R8IR8, MetaDreamer-R8I8, MetaDreamer-R16I8, MAML-R8]
  - compare_overrides   # the typed keys of `overrides` below, each null: the library's default
  - _self_

families: [navigation2d]    # any registered family: navigation2d | cartpole | point_robot | ...
seeds: [0, 1, 2]
# threshold = random + fraction x (best baseline's final return - random); see
# metadreamer_rl.evaluation.comparison
threshold_fraction: 0.8
reference: null             # the method ratios are relative to; null: PEARL-R8 if among the
                            # methods, else the first method
jobs: 1                     # runs in parallel, one process and one thread each
engine: process             # process (a local pool) | ray (pip install 'metadreamer-rl[ray]')
ray_address: null           # with engine=ray: a running cluster's address; null: a local Ray
torch_threads: 1
runs_dir: runs/compare      # the runs (policy/ for MetaDreamer, baselines/ for PEARL and MAML)
output_dir: outputs/compare # {family}__comparison.{json,md,png}

# overrides: per-method run-config fields, every one null (the library's default) unless set:
#   overrides.metadreamer.loop.iterations=10   (MetaDreamerRunConfig: loop, model, ...)
#   overrides.pearl.algo.iterations=10         (BaselineRunConfig, algo: PEARLConfig)
#   overrides.maml.algo.iterations=10          (BaselineRunConfig, algo: MAMLConfig)

hydra:
  run:
    dir: ${output_dir}/hydra
  output_subdir: null
  job:
    chdir: false
  help:
    # --help ends with what every null under overrides takes, per method, on the first family.
    footer: |
      == The defaults: what each null under overrides takes, per method, on ${families[0]} ==
      ${recipe_defaults:compare_recipe,${families},${methods}}
      Powered by Hydra (https://hydra.cc)
      Use --hydra-help to view Hydra specific help
