#!/usr/bin/env bash
# The dashboard's browser test (issue 16): installs Debian's Chromium if it
# is missing, builds pilcod (debug, as `cargo test` already did), and drives
# the dashboard with tests/browser/dashboard.mjs (Node's own WebSocket, no
# npm packages). Pass a folder to also write screenshots of every page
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
cargo build --bin pilcod
node --experimental-websocket --no-warnings tests/browser/dashboard.mjs target/debug/pilcod "$@"
