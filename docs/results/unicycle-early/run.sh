#!/bin/bash
# Unicycle as PILCO's scenario, standard, seed 1, first 5 iterations (binary of 8b5ff00),
# then the checkpoint diagnosis (src/study/unicycle_diagnosis.rs, from_a_checkpoint).
set -e
PILCOD_THREADS=2 pilcod experiment unicycle --method standard --seed 1 --iterations 5 \
  --report standard-s1.json --checkpoint standard-s1.ck 2> standard-s1.err
DIAG_CHECKPOINT=standard-s1.ck DIAG_ITERATIONS=1,2,3,4,5 DIAG_PARTICLES=400 DIAG_ROLLOUTS=100 \
  DIAG_ONE_STEP=2000 cargo test --release --lib study::unicycle_diagnosis::from_a_checkpoint \
  -- --exact --ignored --nocapture > diagnosis.txt
