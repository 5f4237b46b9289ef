#!/bin/bash
# 300-step ForceVLA2 runs on the v2 training set (the evaluated configuration): the attention kernel's effect on the loss
set -e
cd "$(dirname "$0")/../.." && source .venv/bin/activate
for spec in "default 42" "math 42" "default 43"; do
  set -- $spec
  python -m fvla_drake.train --config forcevla2 --data data/forcevla2_sim --out runs/attn_check/$1_$2 --steps 300 --seed $2 \
    --decay-steps 30000 --no-progress --vision-init fvla_drake/front_ends/v2_kp8 --set vision_readout='"keypoints"' \
    --set vision_keypoints=8 --set vision_frozen=true --vision-cache --threads 1 --attention $1 --save-every 300 > runs/attn_check/$1_$2.log 2>&1
done
