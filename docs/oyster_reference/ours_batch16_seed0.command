python benchmarks/oyster_reference.py ours --out docs/oyster_reference/ours_batch16_seed0.csv --iterations 30 --batch-size 16
