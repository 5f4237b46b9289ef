# 2026-12-13T03:26:26  exit 0  97 s
python -m fvla_drake.eval --policy runs/forcevla2-30000/final --trials 20 --seed-start 1000000 --workers 2 --name ForceVLA2 --out results/robustness/eval/forcevla2-base_drop --resume --tasks press_bottle --perturb base_drop
# 2026-12-13T03:31:03  exit 0  277 s
python -m fvla_drake.eval --policy runs/forcevla2-30000/final --trials 20 --seed-start 1000000 --workers 2 --name ForceVLA2 --out results/robustness/eval/forcevla2-vase_rotate --resume --tasks clean_vase --perturb vase_rotate
# 2026-12-13T03:34:32  exit 0  209 s
python -m fvla_drake.eval --policy runs/pi0-30000/final --trials 20 --seed-start 1000000 --workers 2 --name 'π0' --out results/robustness/eval/pi0-base_drop --resume --tasks press_bottle --perturb base_drop
# 2026-12-13T03:38:58  exit 0  266 s
python -m fvla_drake.eval --policy runs/pi0-30000/final --trials 20 --seed-start 1000000 --workers 2 --name 'π0' --out results/robustness/eval/pi0-vase_rotate --resume --tasks clean_vase --perturb vase_rotate
