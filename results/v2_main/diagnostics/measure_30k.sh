#!/bin/bash
# issue 23/21: diagnostics of the v2 30k runs, after the sweep (grasp and place error, swap slopes, probe)
cd "$(dirname "$0")/../../.." && source .venv/bin/activate
D=results/v2_main/diagnostics; mkdir -p $D
for v in forcevla2 pi0 fp_me; do
  R=runs/$v-feaadad330-30000/final
  [ -s $D/grasp_check_$v.json ] || { nice python benchmarks/grasp_check.py $R --trials 12 --time-limit 40 > $D/grasp_check_$v.log 2>&1 && tail -1 $D/grasp_check_$v.log > $D/grasp_check_$v.json; }
  [ -s $D/visual_grounding_$v.json ] || { nice python benchmarks/visual_grounding.py $R --task assemble_gears --data data/forcevla2_dev --probe-data data/forcevla2_sim --probe-test data/forcevla2_dev > $D/visual_grounding_$v.log 2>&1 && tail -1 $D/visual_grounding_$v.log > $D/visual_grounding_$v.json; }
done
echo "post rc=$? $(date)" >> logs/v2_post.log
