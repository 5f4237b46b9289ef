# 2026-12-25T03:01:53  exit 0  8746 s
python -m fvla_drake.train --config pi0 --data data/forcevla2_sim --out runs/pi0-feaadad330-30000 --steps 30000 --no-progress --vision-init fvla_drake/front_ends/v2_kp8 --set 'vision_readout="keypoints"' --set vision_keypoints=8 --set vision_frozen=true --vision-cache --threads 1 --resume
# 2026-12-25T03:24:58  exit 0  10132 s
python -m fvla_drake.train --config forcevla2 --data data/forcevla2_sim --out runs/forcevla2-feaadad330-30000 --steps 30000 --no-progress --vision-init fvla_drake/front_ends/v2_kp8 --set 'vision_readout="keypoints"' --set vision_keypoints=8 --set vision_frozen=true --vision-cache --threads 1 --resume
# 2026-12-25T03:25:58  exit 0  60 s
python -m fvla_drake.calibrate runs/forcevla2-feaadad330-30000/final --data data/forcevla2_dev --write --out runs/forcevla2-feaadad330-30000/calibration.json --no-progress
# 2026-12-25T03:47:49  exit 0  725 s
python -m fvla_drake.eval --policy runs/forcevla2-feaadad330-30000/final --trials 10 --seed-start 2000000 --workers 2 --name 'ForceVLA2, replan5' --out results/v2_main/execution_dev/forcevla2-feaadad330-30000/replan5 --resume --replan-every 5 --no-temporal-ensemble
# 2026-12-25T03:59:27  exit 0  698 s
python -m fvla_drake.eval --policy runs/forcevla2-feaadad330-30000/final --trials 10 --seed-start 2000000 --workers 2 --name 'ForceVLA2, ensemble' --out results/v2_main/execution_dev/forcevla2-feaadad330-30000/ensemble --resume --replan-every 5 --temporal-ensemble
# 2026-12-25T03:59:27  exit 0  1 s
python -m fvla_drake.execution_choice runs/forcevla2-feaadad330-30000/final --evals results/v2_main/execution_dev/forcevla2-feaadad330-30000 --trials 10 --write
# 2026-12-25T04:23:12  exit 0  1424 s
python -m fvla_drake.eval --policy runs/forcevla2-feaadad330-30000/final --trials 20 --seed-start 1000000 --workers 2 --name ForceVLA2 --out results/v2_main/main_table/eval/forcevla2 --resume
# 2026-12-25T04:50:43  exit 0  1650 s
python -m fvla_drake.eval --policy runs/pi0-feaadad330-30000/final --trials 10 --seed-start 2000000 --workers 2 --name 'π0, ensemble' --out results/v2_main/execution_dev/pi0-feaadad330-30000/ensemble --resume --replan-every 5 --temporal-ensemble
# 2026-12-25T04:50:44  exit 0  1 s
python -m fvla_drake.execution_choice runs/pi0-feaadad330-30000/final --evals results/v2_main/execution_dev/pi0-feaadad330-30000 --trials 10 --write
# 2026-12-25T05:27:56  exit 0  2233 s
python -m fvla_drake.eval --policy runs/pi0-feaadad330-30000/final --trials 20 --seed-start 1000000 --workers 2 --name 'π0' --out results/v2_main/main_table/eval/pi0 --resume
# 2026-12-25T05:34:03  exit 0  366 s
python -m fvla_drake.traces --policy ForceVLA2=runs/forcevla2-feaadad330-30000/final --policy 'π0=runs/pi0-feaadad330-30000/final' --seed 1000000 --out results/v2_main/main_table/traces
