# 2026-12-25T05:36:01  exit 0  118 s
python -m fvla_drake.eval --policy runs/forcevla2-feaadad330-30000/final --trials 20 --seed-start 1000000 --workers 2 --name ForceVLA2 --out results/v2_main/robustness/eval/forcevla2-base_drop --resume --tasks press_bottle --perturb base_drop
# 2026-12-25T05:40:00  exit 0  239 s
python -m fvla_drake.eval --policy runs/forcevla2-feaadad330-30000/final --trials 20 --seed-start 1000000 --workers 2 --name ForceVLA2 --out results/v2_main/robustness/eval/forcevla2-vase_rotate --resume --tasks clean_vase --perturb vase_rotate
# 2026-12-25T05:45:05  exit 0  305 s
python -m fvla_drake.eval --policy runs/pi0-feaadad330-30000/final --trials 20 --seed-start 1000000 --workers 2 --name 'π0' --out results/v2_main/robustness/eval/pi0-base_drop --resume --tasks press_bottle --perturb base_drop
# 2026-12-25T05:50:20  exit 0  315 s
python -m fvla_drake.eval --policy runs/pi0-feaadad330-30000/final --trials 20 --seed-start 1000000 --workers 2 --name 'π0' --out results/v2_main/robustness/eval/pi0-vase_rotate --resume --tasks clean_vase --perturb vase_rotate
