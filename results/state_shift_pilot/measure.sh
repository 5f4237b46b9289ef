#!/bin/bash
# the state-shift pilot's measurements (development data only), both arms
cd "$(dirname "$0")/../.." && source .venv/bin/activate
O=results/state_shift_pilot; mkdir -p $O/dev_loss $O/grounding $O/grasp
for arm in ${@:-baseline:runs/moe_choice/no_balance-3000 shift20:runs/state_shift/shift20-3000}; do
  n=${arm%%:*}; r=${arm#*:}
  [ -s $r/calibration.json ] || nice python -m fvla_drake.calibrate $r/final --data data/forcevla2_dev --write --out $r/calibration.json --no-progress > $O/calibrate_$n.log 2>&1
  [ -s $O/dev_loss/$n.json ] || nice python -m fvla_drake.dev_loss $r/final --data data/forcevla2_dev --out $O/dev_loss/$n.json --no-progress > $O/dev_loss/$n.log 2>&1
  [ -s $O/grounding/$n.json ] || { nice python benchmarks/visual_grounding.py $r/final --task assemble_gears --data data/forcevla2_dev > $O/grounding/$n.log 2>&1 && tail -1 $O/grounding/$n.log > $O/grounding/$n.json; }
  [ -s $O/grasp/$n.json ] || { nice python benchmarks/grasp_check.py $r/final --trials 12 > $O/grasp/$n.log 2>&1 && tail -1 $O/grasp/$n.log > $O/grasp/$n.json; }
done
echo "pilot measure done $(date)" >> logs/state_shift20.log
