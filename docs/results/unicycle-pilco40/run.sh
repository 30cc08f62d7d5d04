#!/bin/bash
# Unicycle as PILCO's scenario (settings_unicycle.m), standard, seed 1, 40 iterations (binary of fa514c0).
cd /work/runs/uni40
m=$1; s=$2; f=$m-s$s
PILCOD_THREADS=1 nice -n 19 /work/runs/pilcod-fa514c0 experiment unicycle --method $m --seed $s \
  --report $f.json --checkpoint $f.ck > $f.log 2> $f.err
echo "$f rc=$? $(date +%T)" >> progress.log
