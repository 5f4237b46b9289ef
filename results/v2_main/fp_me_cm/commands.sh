# 2026-12-25T09:32:51  exit 0  22 s
python -m fvla_drake.calibrate runs/fp_me-feaadad330-30000/final --data data/forcevla2_dev --write --out runs/fp_me-feaadad330-30000/calibration.json --no-progress
# 2026-12-25T09:39:50  exit 0  419 s
python -m fvla_drake.eval --policy runs/fp_me-feaadad330-30000/final --trials 10 --seed-start 2000000 --workers 2 --name 'FP + ME, replan5' --out results/v2_main/execution_dev/fp_me-feaadad330-30000/replan5 --resume --replan-every 5 --no-temporal-ensemble
# 2026-12-25T09:48:44  exit 0  534 s
python -m fvla_drake.eval --policy runs/fp_me-feaadad330-30000/final --trials 10 --seed-start 2000000 --workers 2 --name 'FP + ME, ensemble' --out results/v2_main/execution_dev/fp_me-feaadad330-30000/ensemble --resume --replan-every 5 --temporal-ensemble
# 2026-12-25T09:48:44  exit 0  1 s
python -m fvla_drake.execution_choice runs/fp_me-feaadad330-30000/final --evals results/v2_main/execution_dev/fp_me-feaadad330-30000 --trials 10 --write
# 2026-12-25T10:13:59  exit 0  1515 s
python -m fvla_drake.eval --policy runs/fp_me-feaadad330-30000/final --trials 20 --seed-start 1000000 --workers 2 --name 'FP + ME' --out results/v2_main/fp_me_cm/eval/fp_me --resume
