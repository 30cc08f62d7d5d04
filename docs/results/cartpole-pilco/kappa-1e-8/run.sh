#!/bin/bash
# Cart-pole, integral with Σ_κ = 1e-8 I (the paper's choice), otherwise the fresh-starts table's settings.
cd "${OUT:-.}"
m=$1; s=$2; f=$m-s$s-k8
PILCOD_THREADS=1 nice -n 15 pilcod experiment cartpole --method $m --seed $s --iterations 15 \
  --policy-line-searches 150 --policy-evaluations 400 --train-line-searches 300 \
  --sparse-threshold 300 --inducing 300 --sparse-subset 300 --fresh-starts 3 --sigma-kappa 1e-8 \
  --report $f.json --checkpoint $f.ck > $f.log 2> $f.err
echo "$f rc=$? $(date +%T)" >> progress.log
