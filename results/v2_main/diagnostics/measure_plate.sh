#!/bin/bash
# Where the v2 policies' fingers close relative to the buried plate (retrieve_plate), 12 development
# seeds, the task's 30-s trials, each checkpoint at its evaluated execution; the demonstrator beside them.
cd "$(dirname "$0")/../../.." && source .venv/bin/activate
D=results/v2_main/diagnostics/plate; mkdir -p $D
for name in expert forcevla2 pi0 fp_me; do
  case $name in expert) C=expert ;; *) C=runs/$name-feaadad330-30000/final ;; esac
  [ -s $D/plate_check_$name.json ] || { python benchmarks/plate_check.py $C --trials 12 > $D/plate_check_$name.log 2>&1 && tail -n 1 $D/plate_check_$name.log > $D/plate_check_$name.json; }
done
