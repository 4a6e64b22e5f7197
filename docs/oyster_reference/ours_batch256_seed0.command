python benchmarks/oyster_reference.py ours --out /tmp/oyref/ours_b256_s0.csv --iterations 30 --batch-size 256
(copied here; stopped after the iterations listed to free the core.)
