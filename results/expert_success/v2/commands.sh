# Benchmark v2, 2026-12-24, AMD EPYC (family 25 model 1, AVX2), 2 cores, nothing else running.
# wall 1,517 s (350 trials: the hybrid demonstrator, 50 seeds per task, and its perturbations)
python benchmarks/expert_success.py --tasks all --seeds 50 --modes expert --perturb --workers 2 --out results/expert_success/v2
# wall 1,422 s (the 250 position-only trials; the 350 above resumed from episodes.jsonl)
python benchmarks/expert_success.py --tasks all --seeds 50 --modes expert,expert_position_only --perturb --resume --workers 2 --out results/expert_success/v2
