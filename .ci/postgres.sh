#!/usr/bin/env bash
# Install (if needed) and start a local PostgreSQL server for the catalogue tests, then print its
# SQLAlchemy URL as the only line on stdout (everything else goes to stderr):
#
#     export CURATOR_TEST_PG_URL="$(bash .ci/postgres.sh)"
#
# Runs as root. Idempotent: a second call finds the server running and the role/database present.
# The server listens on 127.0.0.1 only (port $CURATOR_PG_PORT, default 5432).
set -euo pipefail

PORT="${CURATOR_PG_PORT:-5432}"
ROLE="${CURATOR_PG_ROLE:-curator}"
PASSWORD="${CURATOR_PG_PASSWORD:-curator}"
DB="${CURATOR_PG_DB:-curator_test}"
log() { echo "postgres.sh: $*" >&2; }

if [ "$(id -u)" != 0 ]; then
    log "must run as root (installs packages and starts the server as the postgres user)"
    exit 1
fi

have_server() {
    command -v pg_ctlcluster >/dev/null 2>&1 && ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1 && return 0
    command -v initdb >/dev/null 2>&1 && command -v pg_ctl >/dev/null 2>&1 && return 0
    return 1
}

if ! have_server; then
    log "installing postgresql (apt-get)"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq >&2
    apt-get install -y -qq postgresql >&2
fi

as_pg() { runuser -u postgres -- "$@"; }

if command -v pg_ctlcluster >/dev/null 2>&1 && ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1; then
    # Debian / Ubuntu cluster tools.
    VER="$(ls /usr/lib/postgresql | sort -V | tail -1)"
    if ! pg_lsclusters -h | awk '{print $1" "$2}' | grep -qx "$VER main"; then
        log "creating cluster $VER/main on port $PORT"
        pg_createcluster "$VER" main --port "$PORT" >&2
    fi
    CLUSTER_PORT="$(pg_lsclusters -h | awk -v v="$VER" '$1==v && $2=="main" {print $3}')"
    if [ "$CLUSTER_PORT" != "$PORT" ]; then
        log "cluster $VER/main is configured for port $CLUSTER_PORT; moving it to $PORT"
        pg_ctlcluster "$VER" main stop >&2 2>/dev/null || true
        pg_conftool "$VER" main set port "$PORT" >&2
    fi
    # Listen on the loopback address only (a drop-in, so postgresql.conf keeps its own text).
    CONFD="/etc/postgresql/$VER/main/conf.d"
    mkdir -p "$CONFD"
    if [ ! -f "$CONFD/curator.conf" ]; then
        echo "listen_addresses = '127.0.0.1'" >"$CONFD/curator.conf"
        pg_ctlcluster "$VER" main status >/dev/null 2>&1 && pg_ctlcluster "$VER" main restart >&2
    fi
    if ! pg_ctlcluster "$VER" main status >/dev/null 2>&1; then
        log "starting cluster $VER/main"
        pg_ctlcluster "$VER" main start >&2
    fi
    HOST_OPTS=(-p "$PORT")
else
    # Plain PostgreSQL binaries (initdb + pg_ctl): a private data directory.
    PGDATA="${CURATOR_PGDATA:-/var/tmp/curator-pg}"
    SOCK="$PGDATA/sock"
    if [ ! -f "$PGDATA/PG_VERSION" ]; then
        log "initdb $PGDATA"
        mkdir -p "$PGDATA"
        chown postgres "$PGDATA"
        as_pg initdb -D "$PGDATA" -A scram-sha-256 --auth-local=peer -U postgres >&2
        mkdir -p "$SOCK" && chown postgres "$SOCK"
    fi
    if ! as_pg pg_ctl -D "$PGDATA" status >/dev/null 2>&1; then
        log "starting server in $PGDATA"
        as_pg pg_ctl -D "$PGDATA" -l "$PGDATA/server.log" -w \
            -o "-p $PORT -c listen_addresses=127.0.0.1 -k $SOCK" start >&2
    fi
    HOST_OPTS=(-p "$PORT" -h "$SOCK")
fi

for _ in $(seq 1 60); do
    if pg_isready -q -h 127.0.0.1 -p "$PORT"; then break; fi
    sleep 0.5
done
pg_isready -h 127.0.0.1 -p "$PORT" >&2

psql_pg() { as_pg psql "${HOST_OPTS[@]}" -v ON_ERROR_STOP=1 -qtA "$@"; }

if [ "$(psql_pg -c "SELECT 1 FROM pg_roles WHERE rolname = '$ROLE'")" != 1 ]; then
    log "creating role $ROLE"
    psql_pg -c "CREATE ROLE \"$ROLE\" LOGIN PASSWORD '$PASSWORD'" >&2
else
    psql_pg -c "ALTER ROLE \"$ROLE\" LOGIN PASSWORD '$PASSWORD'" >&2
fi
if [ "$(psql_pg -c "SELECT 1 FROM pg_database WHERE datname = '$DB'")" != 1 ]; then
    log "creating database $DB"
    psql_pg -c "CREATE DATABASE \"$DB\" OWNER \"$ROLE\"" >&2
fi

URL="postgresql+psycopg://$ROLE:$PASSWORD@127.0.0.1:$PORT/$DB"
# Check the password login over TCP, as the tests will connect.
PGPASSWORD="$PASSWORD" psql -h 127.0.0.1 -p "$PORT" -U "$ROLE" -d "$DB" -qtA -c "SELECT 1" >/dev/null
log "ready: $URL"
echo "$URL"
