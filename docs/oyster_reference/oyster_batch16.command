cd DIR && OMP_NUM_THREADS=1 venv/bin/python launch_experiment.py configs/pr_b16.json
(DIR from `setup`; pr_b16.json is oyster's configs/point-robot.json with num_iterations 40, batch_size 16 and use_gpu false, the config the `oyster` subcommand writes for `--batch-size 16 --iterations 40`; run by hand before that subcommand existed, and stopped after the iterations listed to free the core.)
