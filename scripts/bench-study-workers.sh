#!/usr/bin/env bash
# Issue 15's speed check: a study of 8 short runs with one and with two
# single-slot `pilcod worker` processes (and an API-only `pilcod serve
# --workers 0`) on one database; prints the wall time of each, the
# speed-up and the load average around each (the machine may be shared).
# The study fans out into one job per run, so two workers should take
# about half the time on a machine with two free cores.
#
#   scripts/bench-study-workers.sh                 # SQLite file, 1 and 2 workers, 8 runs
#   DB=postgres scripts/bench-study-workers.sh     # a throwaway PostgreSQL cluster
#   WORKERS="1 2 4" RUNS=8 scripts/bench-study-workers.sh
#
# DB=sqlite (default): a fresh SQLite file per measurement. DB=postgres: a
# fresh database per measurement on the cluster PILCOD_TEST_DATABASE_URL
# names, or on a throwaway one that .ci/postgres.sh starts (initdb in a
# temporary directory, stopped on exit).
#
# Uses $PILCOD if set, else target/release/pilcod (build it first with
# `cargo build --release`; a debug binary works too, slower).
set -euo pipefail
cd "$(dirname "$0")/.."
bin=${PILCOD:-target/release/pilcod}
[ -x "$bin" ] || { echo "no pilcod binary at $bin (cargo build --release, or set PILCOD)" >&2; exit 2; }
workers=${WORKERS:-"1 2"}
runs=${RUNS:-8}
study='{"system": "pendulum", "methods": ["standard"], "seeds": '"$runs"', "iterations": 3,
        "horizon": 30, "policy_budget": {"line_searches": 15, "evaluations": 30},
        "train_budget": {"line_searches": 50, "evaluations": 100}}'

db=${DB:-sqlite}
pids=()
cleanup() { for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done; wait 2>/dev/null || true; }
case $db in
    sqlite) trap cleanup EXIT ;;
    postgres)
        # shellcheck source=../.ci/postgres.sh
        source .ci/postgres.sh
        if [ -z "${PILCOD_TEST_DATABASE_URL:-}" ]; then
            pg_start
            trap 'cleanup; pg_stop' EXIT
        else
            trap cleanup EXIT
        fi
        psql=$(pg_bin_dir)/psql
        ;;
    *) echo "DB must be sqlite or postgres, not $db" >&2; exit 2 ;;
esac

# A fresh database for one measurement, as a URL.
fresh_db() {
    local dir=$1 name=$2
    if [ "$db" = sqlite ]; then
        echo "sqlite://$dir/$name.db"
    else
        local base=${PILCOD_TEST_DATABASE_URL%%\?*} pg="bench_${name}_$$_$RANDOM"
        "$psql" -q "$PILCOD_TEST_DATABASE_URL" -c "CREATE DATABASE $pg" >/dev/null
        echo "${base%/*}/$pg"
    fi
}
load() { cut -d' ' -f1-3 /proc/loadavg; }

# Starts "$@" with JSON logs into $log and waits for the line whose message is $ready.
start() {
    local ready=$1 log=$2; shift 2
    "$bin" "$@" --log-format json 2>"$log" >/dev/null &
    pids+=($!)
    for _ in $(seq 600); do
        grep -q "\"message\":\"$ready\"" "$log" 2>/dev/null && return 0
        sleep 0.1
    done
    echo "pilcod $* did not log '$ready' (see $log)" >&2; exit 1
}

# The machine's own ceiling: two CPU-bound loops side by side against one
# (a VM's two vCPUs, or a busy neighbour, can give well under 2×).
loop() { awk 'BEGIN { for (i = 0; i < 3e7; i++) s += i }'; }
c0=$(date +%s.%N); loop; c1=$(date +%s.%N); loop & loop & wait; c2=$(date +%s.%N)
printf 'machine ceiling: two CPU-bound processes run %.2f× the work of one per unit time (%d cores; load average %s)\n' \
    "$(echo "2 * ($c1 - $c0) / ($c2 - $c1)" | bc -l)" "$(nproc)" "$(load)"

declare -A wall span
for n in $workers; do
    dir=$(mktemp -d)
    PILCOD_DATABASE_URL=$(fresh_db "$dir" "w$n")
    export PILCOD_DATABASE_URL PILCOD_STUDIES_DIR="$dir/studies"
    load0=$(load)
    start "pilcod serving" "$dir/api.log" serve --bind 127.0.0.1:0 --workers 0 --progress-interval-ms 50
    addr=$(grep '"message":"pilcod serving"' "$dir/api.log" | head -1 | jq -r '.addr // .fields.addr')
    for i in $(seq "$n"); do
        start "pilcod worker running" "$dir/worker$i.log" worker --workers 1
    done
    t0=$(date +%s.%N)
    job=$(curl -sf "http://$addr/v1/studies" -H 'content-type: application/json' -d "$study" | jq -r .job.id)
    # Wait on the job's event stream (no client polling to compete with the
    # workers for the CPU; the API reads the row every 50 ms).
    if ! { curl -sfN "http://$addr/v1/jobs/$job/events" || true; } | grep -q -m1 '^event: end'; then
        echo "the study's event stream closed without an end event" >&2; exit 1
    fi
    t1=$(date +%s.%N)
    status=$(curl -sf "http://$addr/v1/jobs/$job" | jq -r .status)
    [ "$status" = succeeded ] || { echo "study $status" >&2; curl -s "http://$addr/v1/jobs/$job" >&2; exit 1; }
    wall[$n]=$(echo "$t1 - $t0" | bc -l)
    # The server's own record of the study, created → finished.
    span[$n]=$(curl -sf "http://$addr/v1/jobs/$job" |
        jq -r '(.finished_at | sub("\\.[0-9]+"; "") | fromdate) as $f0 | (.created_at | sub("\\.[0-9]+"; "") | fromdate) as $c0
               | ($f0 + (.finished_at | capture("\\.(?<d>[0-9]+)").d | "0." + . | tonumber))
               - ($c0 + (.created_at | capture("\\.(?<d>[0-9]+)").d | "0." + . | tonumber))')
    owners=$(curl -sf "http://$addr/v1/jobs?parent_id=$job&limit=1000" | jq -r '[.items[].worker | split("/")[1] | split(".")[0]] | unique | length')
    printf '%s: %s worker process(es): %d runs in %.1f s, %.2f s created → finished (runs taken by %s processes; load average %s before, %s after)\n' \
        "$db" "$n" "$runs" "${wall[$n]}" "${span[$n]}" "$owners" "$load0" "$(load)"
    cleanup; pids=()
    rm -rf "$dir"
done
first=${workers%% *}
for n in $workers; do
    [ "$n" = "$first" ] && continue
    printf '%s: speed-up %s → %s workers: %.2f× on the event stream, %.2f× created → finished\n' "$db" "$first" "$n" \
        "$(echo "${wall[$first]} / ${wall[$n]}" | bc -l)" "$(echo "${span[$first]} / ${span[$n]}" | bc -l)"
done
