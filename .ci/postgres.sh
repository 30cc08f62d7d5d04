# A throwaway PostgreSQL cluster for the tests (sourced by .ci/run; also
# usable by hand: `source .ci/postgres.sh && pg_start`). Installs Debian's
# PostgreSQL if no initdb is found, runs initdb in a temporary directory,
# starts the server on a free loopback port (and a unix socket in that
# directory) with fsync on, exports PILCOD_TEST_DATABASE_URL (the
# cluster's maintenance database; each test creates a database of its own
# on it) and registers pg_stop, which stops the server and removes the
# directory, to run on exit.

pg_bin_dir() {
    local initdb
    initdb=$(command -v initdb 2>/dev/null || true)
    if [ -z "$initdb" ]; then
        initdb=$(ls /usr/lib/postgresql/*/bin/initdb 2>/dev/null | sort -V | tail -n 1 || true)
    fi
    if [ -n "$initdb" ]; then
        dirname "$(readlink -f "$initdb")"
    fi
}

pg_start() {
    local bin
    bin=$(pg_bin_dir)
    if [ -z "$bin" ]; then
        apt-get update
        DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends postgresql
        bin=$(pg_bin_dir)
    fi
    PG_DIR=$(mktemp -d "${TMPDIR:-/tmp}/pilcod-pg.XXXXXX")
    # PostgreSQL refuses to run as root: as root, the cluster belongs to the
    # `postgres` user (which Debian's package creates).
    PG_AS=()
    if [ "$(id -u)" = 0 ]; then
        id postgres >/dev/null 2>&1 || useradd --system --no-create-home postgres
        chown postgres "$PG_DIR"
        PG_AS=(runuser -u postgres --)
    fi
    local port=55432
    while (exec 3<>"/dev/tcp/127.0.0.1/$port") 2>/dev/null; do
        port=$((port + 1))
    done
    "${PG_AS[@]}" "$bin/initdb" -D "$PG_DIR/data" -U pilcod --auth=trust \
        --locale=C.UTF-8 -E UTF8 >"$PG_DIR/initdb.log" 2>&1 || {
        cat "$PG_DIR/initdb.log" >&2
        return 1
    }
    "${PG_AS[@]}" "$bin/pg_ctl" -D "$PG_DIR/data" -l "$PG_DIR/server.log" -w \
        -o "-c fsync=on -c synchronous_commit=on -c listen_addresses=127.0.0.1 -p $port -k $PG_DIR -c max_connections=400" \
        start >/dev/null || {
        cat "$PG_DIR/server.log" >&2
        return 1
    }
    PG_CTL="$bin/pg_ctl"
    export PILCOD_TEST_DATABASE_URL="postgres://pilcod@127.0.0.1:$port/postgres"
    trap pg_stop EXIT
    echo "ci: $("$bin/postgres" --version) on 127.0.0.1:$port ($PG_DIR)"
}

pg_stop() {
    if [ -n "${PG_DIR:-}" ] && [ -d "$PG_DIR/data" ]; then
        "${PG_AS[@]}" "$PG_CTL" -D "$PG_DIR/data" -m fast -w stop >/dev/null 2>&1 || true
        rm -rf "$PG_DIR"
    fi
}
