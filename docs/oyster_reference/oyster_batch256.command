python benchmarks/oyster_reference.py oyster --dir /tmp/oyster_ref --name batch256 --iterations 30 --out docs/oyster_reference/oyster_batch256.csv
(oyster's own RL batch, 256; stopped after the iterations listed to free the core, its progress.csv copied here by hand: the script then copied only at the end.)
