#!/bin/bash
# Cart-pole, the fresh-starts table's settings plus --policy-input-noise (binary of 8d542f1).
cd /work/runs/cart-noise
m=$1; s=$2; f=$m-s$s-noise
PILCOD_THREADS=1 nice -n 12 /work/runs/uni-noise/pilcod-8d542f1 experiment cartpole --method $m --seed $s --iterations 15 \
  --policy-line-searches 150 --policy-evaluations 400 --train-line-searches 300 \
  --sparse-threshold 300 --inducing 300 --sparse-subset 300 --fresh-starts 3 --policy-input-noise \
  --report $f.json --checkpoint $f.ck > $f.log 2> $f.err
echo "$f rc=$? $(date +%T)" >> progress.log
