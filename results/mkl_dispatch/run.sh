#!/bin/bash
# 300-step ForceVLA2 runs (the evaluated configuration: the v2_kp8 front end, frozen and cached) on the
# development set: MKL's kernels chosen by the CPU's features (auto) against MKL's own choice (library),
# and a second seed for the run-to-run noise. The loss's change from the kernels is rounding only.
set -e
cd "$(dirname "$0")/../.." && source .venv/bin/activate
mkdir -p runs/mkl_check
for spec in "auto 42" "library 42" "auto 43"; do
  set -- $spec
  python -m fvla_drake.train --config forcevla2 --data data/forcevla2_dev --out runs/mkl_check/$1_$2 --steps 300 --seed $2 \
    --decay-steps 30000 --no-progress --vision-init fvla_drake/front_ends/v2_kp8 --set vision_readout='"keypoints"' \
    --set vision_keypoints=8 --set vision_frozen=true --vision-cache --threads 1 --mkl-dispatch $1 --save-every 300 \
    > runs/mkl_check/$1_$2.log 2>&1
  cp runs/mkl_check/$1_$2/loss.csv results/mkl_dispatch/loss_$1_$2.csv
done
