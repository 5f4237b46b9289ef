#!/bin/bash
# issue 21: ForceVLA2 with the residual cross-scale MoE (moe_residual, otherwise the evaluated run's settings)
# at step 20,000, against the three 20k figures of measure_fp_me_20k.sh: the grasp (9-s trials) and the
# image/state-swap slopes on the 10 development gear episodes. The run (resumable; the evaluated ForceVLA2's
# command with the residual MoE, the attention kernel that run trained with):
#   python -m fvla_drake.train --config forcevla2 --data data/forcevla2_sim --out runs/forcevla2_residual-feaadad330-30000 \
#     --steps 30000 --no-progress --set moe_residual=true --vision-init fvla_drake/front_ends/v2_kp8 \
#     --set 'vision_readout="keypoints"' --set vision_keypoints=8 --set vision_frozen=true --vision-cache \
#     --threads 2 --attention default          # (add --resume to continue an interrupted run)
cd "$(dirname "$0")/../../.." && source .venv/bin/activate
D=results/v2_main/diagnostics/over_training; mkdir -p $D
R=runs/forcevla2_residual-feaadad330-30000/checkpoints/step_020000
test -d $R || { echo "no $R yet: train to 20,000 steps first (logs/chain.sh's command, --resume)"; exit 1; }
[ -s $D/grasp_check_forcevla2_residual_step020000.json ] || { python benchmarks/grasp_check.py $R --trials 12 --time-limit 9 --temporal-ensemble > $D/grasp_check_forcevla2_residual_step020000.log 2>&1 && tail -n 1 $D/grasp_check_forcevla2_residual_step020000.log > $D/grasp_check_forcevla2_residual_step020000.json; }
[ -s $D/visual_grounding_forcevla2_residual_step020000.json ] || { python benchmarks/visual_grounding.py $R --task assemble_gears --data data/forcevla2_dev > $D/visual_grounding_forcevla2_residual_step020000.log 2>&1 && tail -n 1 $D/visual_grounding_forcevla2_residual_step020000.log > $D/visual_grounding_forcevla2_residual_step020000.json; }
