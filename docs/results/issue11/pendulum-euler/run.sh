#!/bin/bash
# Issue 11's table: one run at a time, nice 15, resumable via --checkpoint.
BIN=/tmp/rel-bin/pilcod
OUT=/tmp/rel-runs
cd $OUT
run() { # name system iterations seed args...
  local name=$1 sys=$2 it=$3 seed=$4; shift 4
  if [ -f $OUT/$name.done ]; then return; fi
  local t0=$(date +%s)
  echo "$(date -u +%T) start $name" >> $OUT/progress.log
  nice -n 15 $BIN experiment $sys --iterations $it --seed $seed "$@" \
     --checkpoint $OUT/$name.ckpt --report $OUT/$name.json --plot $OUT/$name.svg > $OUT/$name.log 2>&1
  local rc=$? t1=$(date +%s)
  echo "$(date -u +%T) end $name rc=$rc wall=$((t1-t0))s" >> $OUT/progress.log
  [ $rc = 0 ] && echo "$((t1-t0))" > $OUT/$name.done
}
for seed in 1 2 3 4 5; do
  run euler-standard-seed$seed pendulum-euler 8 $seed --method standard
  run euler-integral-sie-seed$seed pendulum-euler 8 $seed --method integral --relation semi_implicit_euler
  run euler-integral-learned-seed$seed pendulum-euler 8 $seed --method integral --relation learned
done
for seed in 1 2 3 4 5; do
  run pendulum-integral-learned-seed$seed pendulum 10 $seed --method integral --relation learned
done
echo "$(date -u +%T) all done" >> $OUT/progress.log
