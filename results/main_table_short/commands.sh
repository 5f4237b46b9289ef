# 2026-12-13T05:01:04  exit 0  2984 s
python -m fvla_drake.train --config forcevla2 --data data/forcevla2_sim --out runs/forcevla2-10000 --steps 10000 --no-progress --threads 2 --resume
# 2026-12-13T05:01:37  exit 0  33 s
python -m fvla_drake.calibrate runs/forcevla2-10000/final --data data/forcevla2_dev --write --out runs/forcevla2-10000/calibration.json --no-progress
# 2026-12-13T05:26:01  exit 0  1464 s
python -m fvla_drake.eval --policy runs/forcevla2-10000/final --trials 20 --seed-start 1000000 --workers 2 --name ForceVLA2 --out results/main_table_short/eval/forcevla2 --resume
# 2026-12-13T06:37:18  exit 0  4277 s
python -m fvla_drake.train --config pi0 --data data/forcevla2_sim --out runs/pi0-10000 --steps 10000 --no-progress --threads 2
# 2026-12-13T06:58:43  exit 0  1285 s
python -m fvla_drake.eval --policy runs/pi0-10000/final --trials 20 --seed-start 1000000 --workers 2 --name 'π0' --out results/main_table_short/eval/pi0 --resume
# 2026-12-13T08:10:20  exit 0  3776 s
python -m fvla_drake.train --config pi05 --data data/forcevla2_sim --out runs/pi05-10000 --steps 10000 --no-progress --threads 2
# 2026-12-13T08:31:52  exit 0  1292 s
python -m fvla_drake.eval --policy runs/pi05-10000/final --trials 20 --seed-start 1000000 --workers 2 --name 'π0.5' --out results/main_table_short/eval/pi05 --resume
