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
# 2026-12-25, a third CPU kind: AMD EPYC (family 26 model 2, AVX-512 with BF16), 2 cores
# the demonstrator's 100 trials before the pin (code of this day, numpy's AVX-512 loops on; wall 346 s)
python benchmarks/eval_rerun.py results/cross_cpu/expert_v2_hybrid_amd_rerun --out results/cross_cpu/expert_v2_hybrid_zen5_unpinned --workers 2
# the gears with OpenBLAS's SkylakeX kernels, against the Intel reference (before the pin)
OPENBLAS_CORETYPE=SkylakeX python benchmarks/eval_rerun.py results/expert_eval_seeds/v2/hybrid --tasks assemble_gears --out results/cross_cpu/expert_v2_gears_zen5_openblas_skylakex --workers 2
# the press trials with numpy's AVX-512 loops off (before the pin)
NPY_DISABLE_CPU_FEATURES="X86_V4 AVX512_ICL AVX512_SPR" python benchmarks/eval_rerun.py results/cross_cpu/expert_v2_hybrid_amd_rerun --tasks press_bottle --out results/cross_cpu/expert_v2_press_zen5_numpy_avx2 --workers 2
# all 100 with the package's pin (fvla_drake.cpu_dispatch)
python benchmarks/eval_rerun.py results/cross_cpu/expert_v2_hybrid_amd_rerun --out results/cross_cpu/expert_v2_hybrid_zen5_pinned --workers 2
# the learned policy: v2 ForceVLA2's press trials (made on Zen 3) from the shipped checkpoint; then at its own commit; then torch held to AVX2
python benchmarks/eval_rerun.py results/cross_cpu/forcevla2_v2_main_as_shipped --tasks press_bottle --out results/cross_cpu/forcevla2_v2_press_zen5 --workers 2
git worktree add --detach ../fvla_at_fe6480d fe6480d
python benchmarks/eval_rerun.py results/cross_cpu/forcevla2_v2_main_as_shipped --tasks press_bottle --code ../fvla_at_fe6480d --out results/cross_cpu/forcevla2_v2_press_zen5_at_fe6480d --workers 2   # (policy given as an absolute path then)
ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2 MKL_CBWR=AVX2 NPY_DISABLE_CPU_FEATURES="X86_V4 AVX512_ICL AVX512_SPR" \
    python benchmarks/eval_rerun.py results/cross_cpu/forcevla2_v2_main_as_shipped --tasks press_bottle --out results/cross_cpu/forcevla2_v2_press_zen5_pinned --workers 2
# the training set on Zen 5 with the pin (interrupted after 802 of 1,000 episodes; --resume continues it), compared per episode
python -m fvla_drake.data.generate --tasks all --episodes-per-task 200 --out data/forcevla2_sim --seed 0 --workers 2 --action-noise 0.012 --corrective-share 0.5
python benchmarks/dataset_fingerprint.py data/forcevla2_sim --compare results/cross_cpu/train_set_v2_amd.fingerprint.json
