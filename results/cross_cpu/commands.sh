# Issue 25 item 10: a committed evaluation, made on Intel(R) Xeon(R) Processor @ 2.00GHz (AVX-512),
# rerun on AMD EPYC (family 25 model 1, AVX2), 2 cores, 2026-12-24.
# wall 551 s (the 100 trials; another job shared the machine)
python benchmarks/eval_rerun.py results/expert_eval_seeds/v2/hybrid --out results/cross_cpu/expert_v2_hybrid_amd --workers 2
# the reference's own commit, on the same AMD machine
git worktree add --detach ../fvla_at_60b066a 60b066a
python benchmarks/eval_rerun.py results/expert_eval_seeds/v2/hybrid --tasks assemble_gears --code ../fvla_at_60b066a \
    --out results/cross_cpu/expert_v2_gears_amd_at_60b066a --workers 2
# the AMD trials again on the same AMD machine (2026-12-24), rows with the F/T log digest; wall ~8 min
python benchmarks/eval_rerun.py results/cross_cpu/expert_v2_hybrid_amd --out results/cross_cpu/expert_v2_hybrid_amd_rerun --workers 2
# the development set's fingerprint (AMD EPYC)
python -m fvla_drake.data.generate --tasks all --episodes-per-task 10 --out data/forcevla2_dev --seed 500000 --workers 2
python benchmarks/dataset_fingerprint.py data/forcevla2_dev --out results/cross_cpu/dev_set_v2_amd.fingerprint.json
# the training set regenerated on AMD EPYC (2026-12-24, resumed: 593 of 1,000 episodes in 6,590 s this session, 324 an hour beside other work)
python -m fvla_drake.data.generate --tasks all --episodes-per-task 200 --out data/forcevla2_sim --seed 0 --workers 2 --action-noise 0.012 --corrective-share 0.5 --resume
python -m fvla_drake.data.stats data/forcevla2_sim --out /tmp/stats   # dataset_stats.json -> train_set_v2_amd.dataset_stats.json
python benchmarks/dataset_fingerprint.py data/forcevla2_sim --out results/cross_cpu/train_set_v2_amd.fingerprint.json
