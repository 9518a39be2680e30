# Sourced by .ci/run: a throwaway PostgreSQL 15 server from the machine's own binaries,
# run as the `postgres` user on a loopback port, its cluster removed by `stop_postgres`.
PG_BIN=${PG_BIN:-/usr/lib/postgresql/15/bin}
PG_ROOT=""

start_postgres() {
    PG_ROOT=$(mktemp -d /tmp/immp-ci-postgres.XXXXXX)
    chown postgres "$PG_ROOT"
    local port
    port=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
    # trust on loopback only: a cluster that lives for one CI run, no data worth a password.
    runuser -u postgres -- "$PG_BIN/initdb" --pgdata="$PG_ROOT/data" --username=postgres \
        --auth=trust --encoding=UTF8 --no-instructions >"$PG_ROOT/initdb.log"
    runuser -u postgres -- "$PG_BIN/pg_ctl" --pgdata="$PG_ROOT/data" --log="$PG_ROOT/server.log" \
        --wait --options="-c listen_addresses=127.0.0.1 -p $port -k $PG_ROOT -c fsync=off" start \
        >/dev/null
    export IMMP_TEST_POSTGRES_URL="postgresql+psycopg://postgres@127.0.0.1:$port/postgres"
    echo "postgres: PostgreSQL $("$PG_BIN/postgres" --version | awk '{print $3}') on 127.0.0.1:$port"
}

stop_postgres() {
    if [ -z "$PG_ROOT" ]; then return 0; fi
    if [ -f "$PG_ROOT/data/postmaster.pid" ]; then
        runuser -u postgres -- "$PG_BIN/pg_ctl" --pgdata="$PG_ROOT/data" --mode=immediate \
            --wait stop >/dev/null 2>&1 || true
    fi
    rm -rf "$PG_ROOT"
    PG_ROOT=""
}
