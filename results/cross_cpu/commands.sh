# Issue 25 item 10: a committed evaluation, made on Intel(R) Xeon(R) Processor @ 2.00GHz (AVX-512),
# rerun on AMD EPYC (family 25 model 1, AVX2), 2 cores, 2026-12-24.
# wall 551 s (the 100 trials; another job shared the machine)
python benchmarks/eval_rerun.py results/expert_eval_seeds/v2/hybrid --out results/cross_cpu/expert_v2_hybrid_amd --workers 2
# the reference's own commit, on the same AMD machine
git worktree add --detach ../fvla_at_60b066a 60b066a
python benchmarks/eval_rerun.py results/expert_eval_seeds/v2/hybrid --tasks assemble_gears --code ../fvla_at_60b066a \
    --out results/cross_cpu/expert_v2_gears_amd_at_60b066a --workers 2
