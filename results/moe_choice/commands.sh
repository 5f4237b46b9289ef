# 2026-12-24T22:25:08  exit 0  1365 s
python -m fvla_drake.train --config forcevla2 --data data/forcevla2_sim --out runs/moe_choice/no_balance-3000 --steps 3000 --no-progress --set moe_aux_loss_weight=0.0 --vision-init fvla_drake/front_ends/v2_kp8 --set 'vision_readout="keypoints"' --set vision_keypoints=8 --set vision_frozen=true --vision-cache --threads 1
# 2026-12-24T22:25:24  exit 0  1382 s
python -m fvla_drake.train --config forcevla2 --data data/forcevla2_sim --out runs/moe_choice/phase_gate-3000 --steps 3000 --no-progress --set moe_phase_gate=true --vision-init fvla_drake/front_ends/v2_kp8 --set 'vision_readout="keypoints"' --set vision_keypoints=8 --set vision_frozen=true --vision-cache --threads 1
# 2026-12-24T22:49:21  exit 0  1453 s
python -m fvla_drake.train --config forcevla2 --data data/forcevla2_sim --out runs/moe_choice/dense-3000 --steps 3000 --no-progress --set 'moe_gating="softmax"' --vision-init fvla_drake/front_ends/v2_kp8 --set 'vision_readout="keypoints"' --set vision_keypoints=8 --set vision_frozen=true --vision-cache --threads 1
# 2026-12-24T22:49:31  exit 0  1447 s
python -m fvla_drake.train --config forcevla2 --data data/forcevla2_sim --out runs/moe_choice/dense_no_balance-3000 --steps 3000 --no-progress --set 'moe_gating="softmax"' --set moe_aux_loss_weight=0.0 --vision-init fvla_drake/front_ends/v2_kp8 --set 'vision_readout="keypoints"' --set vision_keypoints=8 --set vision_frozen=true --vision-cache --threads 1
# 2026-12-24T22:50:46  exit 0  75 s
python -m fvla_drake.calibrate runs/moe_choice/base-3000/final --data data/forcevla2_dev --write --out runs/moe_choice/base-3000/calibration.json --no-progress
# 2026-12-24T22:56:08  exit 0  322 s
python -m fvla_drake.eval --policy runs/moe_choice/base-3000/final --trials 4 --seed-start 2000000 --workers 2 --name base --out results/moe_choice/eval/base --resume
# 2026-12-24T22:56:36  exit 0  28 s
python -m fvla_drake.calibrate runs/moe_choice/no_balance-3000/final --data data/forcevla2_dev --write --out runs/moe_choice/no_balance-3000/calibration.json --no-progress
# 2026-12-24T23:01:00  exit 0  263 s
python -m fvla_drake.eval --policy runs/moe_choice/no_balance-3000/final --trials 4 --seed-start 2000000 --workers 2 --name no_balance --out results/moe_choice/eval/no_balance --resume
# 2026-12-24T23:01:26  exit 0  27 s
python -m fvla_drake.calibrate runs/moe_choice/phase_gate-3000/final --data data/forcevla2_dev --write --out runs/moe_choice/phase_gate-3000/calibration.json --no-progress
# 2026-12-24T23:05:36  exit 0  250 s
python -m fvla_drake.eval --policy runs/moe_choice/phase_gate-3000/final --trials 4 --seed-start 2000000 --workers 2 --name phase_gate --out results/moe_choice/eval/phase_gate --resume
# 2026-12-24T23:06:09  exit 0  33 s
python -m fvla_drake.calibrate runs/moe_choice/dense-3000/final --data data/forcevla2_dev --write --out runs/moe_choice/dense-3000/calibration.json --no-progress
# 2026-12-24T23:10:05  exit 0  236 s
python -m fvla_drake.eval --policy runs/moe_choice/dense-3000/final --trials 4 --seed-start 2000000 --workers 2 --name dense --out results/moe_choice/eval/dense --resume
# 2026-12-24T23:10:37  exit 0  32 s
python -m fvla_drake.calibrate runs/moe_choice/dense_no_balance-3000/final --data data/forcevla2_dev --write --out runs/moe_choice/dense_no_balance-3000/calibration.json --no-progress
# 2026-12-24T23:13:59  exit 0  202 s
python -m fvla_drake.eval --policy runs/moe_choice/dense_no_balance-3000/final --trials 4 --seed-start 2000000 --workers 2 --name dense_no_balance --out results/moe_choice/eval/dense_no_balance --resume
# Run by hand beside the sweep (each arm's development loss as soon as it was trained; the sweep's own
# command, which then skipped them), 2026-12-24T22:21-22:55, 166-250 s each, the trainings running:
python -m fvla_drake.dev_loss runs/moe_choice/ARM-3000/final --data data/forcevla2_dev --out results/moe_choice/dev_loss/ARM.json --no-progress
# The base arm's run is runs/fe_choice/kp8_kp8fe_frozen (2026-12-24T21:26, the front-end choice), copied to
# runs/moe_choice/base-3000: the same command, seed and front end (the packaged v2_kp8 has the same bytes as
# runs/front_end_v2_kp8), so it was not trained twice; its development loss is the same to every digit:
python -m fvla_drake.train --config forcevla2 --data data/forcevla2_sim --out runs/fe_choice/kp8_kp8fe_frozen --steps 3000 --seed 42 --threads 1 --no-progress --vision-init runs/front_end_v2_kp8 --set vision_readout=keypoints --set vision_keypoints=8 --set vision_frozen=true --vision-cache
