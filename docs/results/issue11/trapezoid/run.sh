#!/bin/bash
# Context for issue 11's table: the relation the API offered before, eq. 8's trapezoid, on the semi-implicit plant.
BIN=/tmp/rel-bin/pilcod
OUT=/tmp/rel-runs/trapezoid
mkdir -p $OUT; cd $OUT
for seed in 1 2 3 4 5; do
  name=euler-integral-trapezoid-seed$seed
  [ -f $OUT/$name.done ] && continue
  t0=$(date +%s)
  echo "$(date -u +%T) start $name" >> $OUT/progress.log
  nice -n 15 $BIN experiment pendulum-euler --method integral --relation trapezoid --iterations 8 --seed $seed \
    --checkpoint $OUT/$name.ckpt --report $OUT/$name.json --plot $OUT/$name.svg > $OUT/$name.log 2>&1
  rc=$?; t1=$(date +%s)
  echo "$(date -u +%T) end $name rc=$rc wall=$((t1-t0))s" >> $OUT/progress.log
  [ $rc = 0 ] && echo "$((t1-t0))" > $OUT/$name.done
done
echo "$(date -u +%T) all done" >> $OUT/progress.log
