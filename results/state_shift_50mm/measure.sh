#!/bin/bash
# the 50-mm state shift's measurements on development data: image/state-swap slopes at steps 5,000 and 9,000 (ForceVLA2's
# 9k figures in results/v2_main/diagnostics), the grasp at step 10,000 (ForceVLA2's and pi0's 10k grasp checks,
# over_training/), and each later step given as an argument (e.g. 20000).
cd "$(dirname "$0")/../.." && source .venv/bin/activate
O=results/state_shift_50mm; R=runs/forcevla2_shift50-feaadad330-30000/checkpoints
for step in ${@:-5000 9000 10000}; do
  s=$(printf "%06d" $step); C=$R/step_$s
  [ -d $C ] || { echo "no checkpoint $C yet"; continue; }
  if [ $step != 10000 ]; then
    [ -s $O/visual_grounding_step$s.json ] || { python benchmarks/visual_grounding.py $C --task assemble_gears --data data/forcevla2_dev > $O/visual_grounding_step$s.log 2>&1 && tail -n 1 $O/visual_grounding_step$s.log > $O/visual_grounding_step$s.json; }
  fi
  if [ $step != 9000 ]; then
    [ -s $O/grasp_check_step$s.json ] || { python benchmarks/grasp_check.py $C --trials 12 --time-limit 9 --temporal-ensemble > $O/grasp_check_step$s.log 2>&1 && tail -n 1 $O/grasp_check_step$s.log > $O/grasp_check_step$s.json; }
  fi
done
