#!/bin/bash
cd /work/runs/cart-fs
m=$1; s=$2; fs=$3; f=$m-s$s-fs$fs
nice -n 10 /work/runs/pilcod-fa514c0 experiment cartpole --method $m --seed $s --iterations 15 \
  --policy-line-searches 150 --policy-evaluations 400 --train-line-searches 300 \
  --sparse-threshold 300 --inducing 300 --sparse-subset 300 --fresh-starts $fs \
  --report $f.json --checkpoint $f.ck > $f.log 2> $f.err
echo "$f rc=$? $(date +%T)" >> progress.log
