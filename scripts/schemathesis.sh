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
# (`cargo build`) and runs it on a free loopback port with a fresh SQLite
# file: first with one worker, to make one of each resource (dataset,
# rollout, model, policy, experiment, study, job) whose ids the by-id
# operations are tested with (schemathesis.toml reads them from
# PILCOD_ST_*), then again on the same file with no workers, so the
# experiments and studies schemathesis creates stay queued instead of
# taking the machine. Stops the server at the end. schemathesis.toml (at
# the repository root, read from the working directory) loads
# scripts/schemathesis_hooks.py, which puts those ids into the by-id
# requests and holds the one relaxation (cross-field rules), and says why.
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
server=
start() {
    target/debug/pilcod serve --database-url "sqlite://$tmp/st.db" --bind "127.0.0.1:$port" \
        --workers "$1" >>"$tmp/server.log" 2>&1 &
    server=$!
    for _ in $(seq 100); do
        curl -fsS "$url/healthz" >/dev/null 2>&1 && return
        kill -0 "$server" 2>/dev/null || { cat "$tmp/server.log" >&2; exit 1; }
        sleep 0.1
    done
    echo "pilcod did not start" >&2
    exit 1
}
stop() {
    if [ -n "$server" ]; then
        kill "$server" 2>/dev/null || true
        wait "$server" 2>/dev/null || true
        server=
    fi
}
trap 'stop; rm -rf "$tmp"' EXIT

# POST $1 with body $2; prints the value at the JSON path $3 (e.g. .job.id).
post() {
    curl -fsS -H 'content-type: application/json' -d "$2" "$url$1" |
        python3 -c "import json, sys; v = json.load(sys.stdin)
for k in '$3'.strip('.').split('.'): v = v[k]
print(v)"
}

start 1
dataset=$(post /v1/datasets '{"name": "pendulum", "state_dim": 2, "action_dim": 1, "dt": 0.1,
    "state_names": ["dtheta", "theta"], "angle_states": [1], "action_bounds": [3.0],
    "position_velocity_pairs": [[1, 0]]}' .id)
rollout=$(post "/v1/datasets/$dataset/rollouts" '{"states": [[0, 0], [0.1, 0.01], [0.15, 0.03],
    [0.1, 0.04]], "actions": [[1.0], [0.5], [-0.5]]}' .id)
hyp='{"lengthscales": [1, 1, 1, 1], "signal_std": 1, "noise_std": 0.01}'
model=$(post /v1/models "{\"dataset_id\": \"$dataset\", \"method\": \"standard\",
    \"hyperparameters\": [$hyp, $hyp]}" .id)
job=$(post /v1/policies/optimize "{\"model_id\": \"$model\", \"policy\": {\"type\": \"rbf\",
    \"centres\": 2}, \"cost\": {\"type\": \"pendulum\"}, \"horizon\": 3,
    \"initial\": {\"mean\": [0, 0], \"cov\": [[0.01, 0], [0, 0.01]]},
    \"budget\": {\"line_searches\": 2}}" .job.id)
for _ in $(seq 300); do
    status=$(curl -fsS "$url/v1/jobs/$job" | python3 -c 'import json, sys; print(json.load(sys.stdin)["status"])')
    [ "$status" = succeeded ] && break
    [ "$status" = failed ] || [ "$status" = cancelled ] && { echo "policy job $status" >&2; exit 1; }
    sleep 0.1
done
policy=$(curl -fsS "$url/v1/jobs/$job" | python3 -c 'import json, sys; print(json.load(sys.stdin)["result"]["policy_id"])')
stop
start 0
experiment=$(post /v1/experiments '{"system": "pendulum", "method": "integral", "iterations": 1}' .experiment.id)
study=$(post /v1/studies '{"system": "pendulum", "seeds": 1, "iterations": 1}' .study.id)
export PILCOD_ST_DATASET=$dataset PILCOD_ST_ROLLOUT=$rollout PILCOD_ST_MODEL=$model \
    PILCOD_ST_POLICY=$policy PILCOD_ST_JOB=$job PILCOD_ST_EXPERIMENT=$experiment \
    PILCOD_ST_STUDY=$study

"$st" run api/openapi.json --url "$url" -c all --max-examples 30 --no-color "$@"
