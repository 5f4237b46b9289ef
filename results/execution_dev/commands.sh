#!/bin/bash
# ForceVLA2 (shipped) execution settings on development seeds 2,000,000-2,000,009 (never the evaluation seeds).
cd "$(dirname "$0")/../.."
P=python
O=results/execution_dev
$P -m fvla_drake.eval --policy forcevla2 --tasks all --trials 10 --seed-start 2000000 --workers 2 --name "replan every 5 (default)" --out $O/replan5 --resume
$P -m fvla_drake.eval --policy forcevla2 --tasks all --trials 10 --seed-start 2000000 --workers 2 --replan-every 1 --name "replan every 1" --out $O/replan1 --resume
$P -m fvla_drake.eval --policy forcevla2 --tasks all --trials 10 --seed-start 2000000 --workers 2 --temporal-ensemble --name "temporal ensemble" --out $O/ensemble --resume
$P -m fvla_drake.eval --policy forcevla2 --tasks all --trials 10 --seed-start 2000000 --workers 2 --replan-every 10 --name "replan every 10" --out $O/replan10 --resume
