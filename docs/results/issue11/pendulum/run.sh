#!/bin/bash
# The paper's pendulum, integral + learned relation, with the settings of
# docs/results.md's issue-4 check (pilcod study pendulum defaults).
BIN=/tmp/rel-bin/pilcod
OUT=/tmp/rel-runs/pendulum
mkdir -p $OUT; cd $OUT
for seed in 1 2 3 4 5; do
  name=pendulum-integral-learned-seed$seed
  [ -f $OUT/$name.done ] && continue
  t0=$(date +%s)
  echo "$(date -u +%T) start $name" >> $OUT/progress.log
  nice -n 15 $BIN experiment pendulum --method integral --relation learned --iterations 10 --seed $seed \
    --policy-line-searches 50 --policy-evaluations 100 --train-line-searches 100 --fresh-starts 1 \
    --checkpoint $OUT/$name.ckpt --report $OUT/$name.json --plot $OUT/$name.svg > $OUT/$name.log 2>&1
  rc=$?; t1=$(date +%s)
  echo "$(date -u +%T) end $name rc=$rc wall=$((t1-t0))s" >> $OUT/progress.log
  [ $rc = 0 ] && echo "$((t1-t0))" > $OUT/$name.done
done
echo "$(date -u +%T) all done" >> $OUT/progress.log
