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
# the three loss curves (loss.png)
python - <<'PY'
import csv, matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt
fig, ax = plt.subplots(figsize=(6, 3.5))
for n, st in [("auto_42", "-"), ("library_42", "--"), ("auto_43", ":")]:
    r = list(csv.DictReader(open(f"results/mkl_dispatch/loss_{n}.csv")))
    ax.plot([int(x["step"]) for x in r], [float(x["loss"]) for x in r], st, label=n.replace("_", ", seed "))
ax.set_xlabel("step"); ax.set_ylabel("training loss"); ax.legend(); ax.set_title("MKL kernels: auto vs library (Zen 5)")
fig.tight_layout(); fig.savefig("results/mkl_dispatch/loss.png", dpi=100)
PY
