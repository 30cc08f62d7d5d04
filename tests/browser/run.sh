#!/usr/bin/env bash
# The dashboard's browser test (issue 16): installs Debian's Chromium if it
# is missing, builds pilcod (debug) unless $PILCOD_BIN names a binary
# (.ci/run passes the one `cargo test --all-targets` just built: a plain
# `cargo build` resolves the dependencies' features without the
# dev-dependencies and rebuilds ~150 crates, 11 minutes on 2 cores), and
# drives the dashboard with tests/browser/dashboard.mjs (Node's own
# WebSocket, no npm packages). Pass a folder to also write screenshots of every page
# (docs/screenshots/ is made with `tests/browser/run.sh docs/screenshots`).
set -euo pipefail
cd "$(dirname "$0")/../.."

if [ ! -x /usr/bin/chromium ]; then
    apt-get update
    DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends chromium
fi
if ! command -v node >/dev/null 2>&1; then
    apt-get update
    DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends nodejs
fi
bin=${PILCOD_BIN:-}
if [ -z "$bin" ]; then
    cargo build --bin pilcod
    bin=target/debug/pilcod
fi
node --experimental-websocket --no-warnings tests/browser/dashboard.mjs "$bin" "$@"
