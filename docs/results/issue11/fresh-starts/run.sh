#!/bin/sh
# The fresh-start probe of docs/results.md ("What the paper pendulum's local
# minima need"): binary of fa514c0 (`cargo build --release`), nice -n 19,
# one run at a time beside three engineers' builds (load average 6-8).
P=pilcod
B="--policy-line-searches 50 --policy-evaluations 100 --train-line-searches 100"
$P experiment pendulum --method integral --relation learned --iterations 6 --seed 4 $B \
    --fresh-starts 1 --report learned-s4-fs1.json > learned-s4-fs1.log 2>&1
for K in 1 2 3 4 5; do
  $P experiment pendulum --method integral --relation learned --iterations 6 --seed $K $B \
      --fresh-starts 3 --report learned-s$K-fs3.json > learned-s$K-fs3.log 2>&1
done
