#!/bin/bash
# issue 21 ("Sight"): ForceVLA2, the evaluated run's settings, with the proprioceptive position shifted in
# training by up to 50 mm (the scenes' scale: the gear is drawn in an 8 x 6 cm area), the action's targets
# kept in place (train --state-shift). 20,000 steps of the 30,000-step schedule (--stop-after: the budget
# at which ForceVLA2's and w/o MoE's grasps were compared, results/v2_main/diagnostics); --resume continues.
cd "$(dirname "$0")/../.." && source .venv/bin/activate
python -m fvla_drake.train --config forcevla2 --data data/forcevla2_sim --out runs/forcevla2_shift50-feaadad330-30000 \
    --steps 30000 --stop-after 20000 --no-progress --vision-init fvla_drake/front_ends/v2_kp8 \
    --set 'vision_readout="keypoints"' --set vision_keypoints=8 --set vision_frozen=true --vision-cache \
    --threads 2 --state-shift 0.05 $( [ -e runs/forcevla2_shift50-feaadad330-30000/checkpoints/last ] && echo --resume )
