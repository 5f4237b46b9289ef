# Benchmark v2: the scripted hybrid demonstrator on the evaluation scenes (seeds 1,000,000-1,000,019
# per task), 2026-12-17, Intel(R) Xeon(R) Processor @ 2.00GHz, 2 cores.
# wall 977 s
python -m fvla_drake.eval --policy expert --tasks all --trials 20 --workers 2 --name "demonstrator (hybrid)" --out results/expert_eval_seeds/v2/hybrid
# wall 103 s
python -m fvla_drake.eval --policy expert --tasks press_bottle --perturb base_drop --trials 20 --workers 2 --name "demonstrator (hybrid, base_drop)" --out results/expert_eval_seeds/v2/hybrid_base_drop
# wall 117 s
python -m fvla_drake.eval --policy expert --tasks clean_vase --perturb vase_rotate --trials 20 --workers 2 --name "demonstrator (hybrid, vase_rotate)" --out results/expert_eval_seeds/v2/hybrid_vase_rotate
