#!/bin/bash
# Unicycle (PILCO's scenario), standard, with --policy-input-noise (binary of 8d542f1).
# Seed 1: 5 iterations, then continued from the checkpoint to 15 (same numbers as one command).
set -e
PILCOD_THREADS=2 pilcod experiment unicycle --method standard --seed 1 --iterations 15 \
  --policy-input-noise --report standard-s1-noise.json --checkpoint standard-s1-noise.ck
# Seed 2, with and without the option (one thread each, side by side).
PILCOD_THREADS=1 pilcod experiment unicycle --method standard --seed 2 --iterations 10 \
  --policy-input-noise --report standard-s2-noise.json --checkpoint standard-s2-noise.ck &
PILCOD_THREADS=1 pilcod experiment unicycle --method standard --seed 2 --iterations 10 \
  --report standard-s2.json --checkpoint standard-s2.ck &
wait
# The diagnosis of the seed-1 run's first 5 iterations.
DIAG_CHECKPOINT=standard-s1-it5.ck DIAG_ITERATIONS=1,2,3,4,5 DIAG_PARTICLES=400 DIAG_ROLLOUTS=100 \
  cargo test --release --lib study::unicycle_diagnosis::from_a_checkpoint -- --exact --ignored --nocapture \
  > diagnosis-it5.txt
