# 2026-12-12T21:39:18  exit 0  8655 s
python -m fvla_drake.train --config forcevla2 --data data/forcevla2_sim --out runs/forcevla2-30000 --steps 30000 --no-progress --threads 2 --resume
# 2026-12-12T21:39:57  exit 0  39 s
python -m fvla_drake.calibrate runs/forcevla2-30000/final --data data/forcevla2_dev --write --out runs/forcevla2-30000/calibration.json --no-progress
# 2026-12-12T22:02:50  exit 0  1373 s
python -m fvla_drake.eval --policy runs/forcevla2-30000/final --trials 20 --seed-start 1000000 --workers 2 --name ForceVLA2 --out results/main_table/eval/forcevla2 --resume
# 2026-12-12T22:59:00  exit 0  490 s  (by hand, after assemble_gears gained the gear_not_lifted class: its 20 lines removed from episodes.jsonl, rerun; the other tasks kept)
python -m fvla_drake.eval --policy runs/forcevla2-30000/final --trials 20 --seed-start 1000000 --workers 2 --name ForceVLA2 --out results/main_table/eval/forcevla2 --resume
# 2026-12-13T02:56:52  exit 0  6577 s
python -m fvla_drake.train --config pi0 --data data/forcevla2_sim --out runs/pi0-30000 --steps 30000 --no-progress --threads 2 --resume
# 2026-12-13T03:19:43  exit 0  1371 s
python -m fvla_drake.eval --policy runs/pi0-30000/final --trials 20 --seed-start 1000000 --workers 2 --name 'π0' --out results/main_table/eval/pi0 --resume
# 2026-12-13T03:24:50  exit 0  307 s
python -m fvla_drake.traces --policy ForceVLA2=runs/forcevla2-30000/final --policy 'π0=runs/pi0-30000/final' --seed 1000000 --out results/main_table/traces
