#!/usr/bin/env bash
# Issue 15's queue benchmark on SQLite and PostgreSQL (benches/queue.rs):
# claim latency with 4 workers polling an idle queue, and the throughput of
# claim + complete for 1000 trivial jobs. Starts a throwaway PostgreSQL
# cluster (.ci/postgres.sh: initdb in a temporary directory, fsync on,
# stopped on exit) unless PILCOD_TEST_DATABASE_URL already names one.
#
#   scripts/bench-queue.sh                        # dev profile
#   PROFILE=release scripts/bench-queue.sh
#   Q_WORKERS=4 Q_JOBS=1000 Q_IDLE_SECS=10 Q_POLL_MS=25 scripts/bench-queue.sh
set -euo pipefail
cd "$(dirname "$0")/.."
if [ -z "${PILCOD_TEST_DATABASE_URL:-}" ]; then
    # shellcheck source=../.ci/postgres.sh
    source .ci/postgres.sh
    pg_start
fi
nice -n 10 cargo bench --profile "${PROFILE:-dev}" --bench queue
