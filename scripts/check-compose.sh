#!/usr/bin/env bash
# Validates docker-compose.yml without a Docker engine (none runs on the
# development machines or in CI): `docker compose config` (the Compose v2
# plugin) or, where only that exists, Debian's `docker-compose` 1.29
# (installed from the distribution's packages if neither is there), which
# parses the file, checks it against the Compose schema and prints it
# normalised; neither contacts an engine. Then checks that the roles the
# file runs are exactly the README's ("Scaling out") and those the
# multi-process tests start (tests/api/workers.rs: API_ROLE, WORKER_ROLE).
#
#   scripts/check-compose.sh
set -euo pipefail
cd "$(dirname "$0")/.."

if docker compose version >/dev/null 2>&1; then
    compose=(docker compose)
elif command -v docker-compose >/dev/null 2>&1; then
    compose=(docker-compose)
else
    apt-get update
    DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends docker-compose
    compose=(docker-compose)
fi
normalised=$(PILCOD_API_TOKEN=check "${compose[@]}" -f docker-compose.yml config)
echo "compose: docker-compose.yml is valid (${compose[*]} config, no engine needed)"

# service → its command, one "service: arg arg …" line each.
commands=$(printf '%s\n' "$normalised" | python3 -c '
import sys, yaml
for name, svc in sorted(yaml.safe_load(sys.stdin)["services"].items()):
    if "command" in svc:
        cmd = svc["command"]
        print(name + ": " + (" ".join(cmd) if isinstance(cmd, list) else cmd))
')
fail=0
expect() { # service, args as the test's constant lists them
    local service=$1 args=$2
    local got
    got=$(printf '%s\n' "$commands" | sed -n "s/^$service: //p")
    if [ "$got" != "$args" ]; then
        echo "compose: service $service runs '$got', expected '$args'" >&2; fail=1
    fi
    if ! grep -q "pilcod $args" README.md; then
        echo "compose: README does not give 'pilcod $args'" >&2; fail=1
    fi
}
# The roles as tests/api/workers.rs starts them (its constants).
role() {
    sed -n "s/^const $1: \[&str; [0-9]*\] = \[\(.*\)\];/\1/p" tests/api/workers.rs | tr -d '",'
}
api=$(role API_ROLE); worker=$(role WORKER_ROLE)
[ -n "$api" ] && [ -n "$worker" ] || { echo "compose: API_ROLE/WORKER_ROLE not found in tests/api/workers.rs" >&2; exit 1; }
expect api "$api"
expect worker "$worker"
[ "$fail" = 0 ] || exit 1
echo "compose: api runs 'pilcod $api', worker 'pilcod $worker', as the README and tests/api/workers.rs"
