#!/bin/bash
# issue 21: the "w/o MoE" ablation (fp_me: ForceVLA2 with cross_moe off, otherwise the evaluated run's settings)
# at step 20,000 against ForceVLA2 and pi0 at the same step: the grasp (9-s trials) and the image/state-swap slopes.
cd "$(dirname "$0")/../../.." && source .venv/bin/activate
D=results/v2_main/diagnostics/over_training; mkdir -p $D
R=runs/fp_me-feaadad330-30000/checkpoints/step_020000
[ -s $D/grasp_check_fp_me_step020000.json ] || { python benchmarks/grasp_check.py $R --trials 12 --time-limit 9 --temporal-ensemble > $D/grasp_check_fp_me_step020000.log 2>&1 && tail -n 1 $D/grasp_check_fp_me_step020000.log > $D/grasp_check_fp_me_step020000.json; }
for run in fp_me forcevla2 pi0; do
  C=runs/$run-feaadad330-30000/checkpoints/step_020000
  [ -s $D/visual_grounding_${run}_step020000.json ] || { python benchmarks/visual_grounding.py $C --task assemble_gears --data data/forcevla2_dev > $D/visual_grounding_${run}_step020000.log 2>&1 && tail -n 1 $D/visual_grounding_${run}_step020000.log > $D/visual_grounding_${run}_step020000.json; }
done
