#!/usr/bin/env bash
# Schemathesis against the real server (issue 14): every operation of
# api/openapi.json, every check (`-c all`), the four phases (examples,
# coverage, fuzzing, stateful). Exits non-zero when schemathesis reports a
# failure.
#
#   scripts/schemathesis.sh                     # 30 examples per operation
#   scripts/schemathesis.sh --max-examples 100  # extra arguments go to `schemathesis run`
#
# Uses $SCHEMATHESIS if set, else a venv in target/schemathesis-venv
# (created with pip on first use, schemathesis pinned). Builds pilcod
# (`cargo build`), starts it on a free loopback port with a fresh SQLite
# file and one job worker, and stops it at the end. schemathesis.toml (at
# the repository root, read from the working directory) holds the one
# relaxation and the test data of the by-id operations.
set -euo pipefail
cd "$(dirname "$0")/.."

version=4.32.5
venv=target/schemathesis-venv
st=${SCHEMATHESIS:-}
if [ -z "$st" ]; then
    st=$venv/bin/schemathesis
    if [ ! -x "$st" ]; then
        python3 -m venv "$venv"
        "$venv/bin/pip" install --quiet "schemathesis==$version"
    fi
fi

cargo build --quiet
tmp=$(mktemp -d)
port=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
url=http://127.0.0.1:$port
target/debug/pilcod serve --database-url "sqlite://$tmp/st.db" --bind "127.0.0.1:$port" \
    --workers 1 >"$tmp/server.log" 2>&1 &
server=$!
cleanup() {
    kill "$server" 2>/dev/null || true
    wait "$server" 2>/dev/null || true
    rm -rf "$tmp"
}
trap cleanup EXIT
for _ in $(seq 100); do
    curl -fsS "$url/healthz" >/dev/null 2>&1 && break
    kill -0 "$server" 2>/dev/null || { cat "$tmp/server.log" >&2; exit 1; }
    sleep 0.1
done

"$st" run api/openapi.json --url "$url" -c all --max-examples 30 --no-color "$@"
