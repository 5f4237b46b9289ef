# The execution chosen on development seeds (results/execution_dev: temporal ensemble), on the
# evaluation seeds 1,000,000-1,000,019 (2026-12-17, 2 cores). The shipped checkpoint's weights are
# the main table's 30k-step ForceVLA2 run (float32), so the rows compare execution alone.
# wall 1,779 s
python -m fvla_drake.eval --policy forcevla2 --tasks all --trials 20 --workers 2 --temporal-ensemble --name "ForceVLA2, temporal ensemble" --out results/execution_eval/forcevla2_ensemble --resume
python -m fvla_drake.eval --policy forcevla2 --tasks press_bottle --perturb base_drop --trials 20 --workers 2 --temporal-ensemble --name "ForceVLA2, temporal ensemble (base_drop)" --out results/execution_eval/forcevla2_ensemble_base_drop --resume
python -m fvla_drake.eval --policy forcevla2 --tasks clean_vase --perturb vase_rotate --trials 20 --workers 2 --temporal-ensemble --name "ForceVLA2, temporal ensemble (vase_rotate)" --out results/execution_eval/forcevla2_ensemble_vase_rotate --resume
