#!/usr/bin/env bash
# A throwaway local PostgreSQL server for the Optuna storage tests (`pytest -m postgres`).
#
#   export TELEOP_JAX_POSTGRES_URL=$(bash scripts/postgres.sh)      # start (idempotent), print the URL
#   bash scripts/postgres.sh stop                                    # stop it and delete its data
#
# Installs the server with apt-get only when no PostgreSQL server binary is found. The cluster lives
# in $TELEOP_JAX_PG_DIR (default /tmp/teleop-jax-pg), owned by the `postgres` system user when run as
# root, listens on 127.0.0.1:$TELEOP_JAX_PG_PORT (default 54329) only, trusts local connections, and
# holds one database, teleop_jax_test. Logs go to stderr; stdout is the URL alone.
# Optuna's RDBStorage reaches PostgreSQL through SQLAlchemy's default driver, psycopg (version 3;
# the learn extra installs psycopg[binary]).
set -euo pipefail

DIR=${TELEOP_JAX_PG_DIR:-/tmp/teleop-jax-pg}
PORT=${TELEOP_JAX_PG_PORT:-54329}
DB=teleop_jax_test
USER_NAME=postgres

log() { echo "postgres.sh: $*" >&2; }

find_bindir() {
  local d
  if command -v pg_config >/dev/null 2>&1; then
    d=$(pg_config --bindir 2>/dev/null || true)
    if [ -n "$d" ] && [ -x "$d/postgres" ]; then echo "$d"; return 0; fi
  fi
  for d in $(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V -r); do
    if [ -x "$d/postgres" ] && [ -x "$d/initdb" ]; then echo "$d"; return 0; fi
  done
  return 1
}

BIN=$(find_bindir || true)
if [ -z "$BIN" ]; then
  if [ "${1:-}" = stop ]; then log "no PostgreSQL installed; nothing to stop"; exit 0; fi
  log "no PostgreSQL server found; installing it with apt-get"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq >&2
  apt-get install -y -qq postgresql >&2
  BIN=$(find_bindir) || { log "PostgreSQL installed but no server binary found"; exit 1; }
fi

# run a command as the cluster owner (root may not run the server)
as_owner() {
  if [ "$(id -u)" = 0 ]; then
    id "$USER_NAME" >/dev/null 2>&1 || useradd --system --home-dir /var/lib/postgresql --shell /bin/sh "$USER_NAME"
    su -s /bin/sh "$USER_NAME" -c "$(printf '%q ' "$@")"
  else
    "$@"
  fi
}

if [ "$(id -u)" != 0 ]; then USER_NAME=$(id -un); fi

if [ "${1:-}" = stop ]; then
  if [ -f "$DIR/data/PG_VERSION" ]; then
    as_owner "$BIN/pg_ctl" -D "$DIR/data" -m fast stop >&2 || true
  fi
  rm -rf "$DIR"
  log "stopped, removed $DIR"
  exit 0
fi

if [ ! -f "$DIR/data/PG_VERSION" ]; then
  rm -rf "$DIR"
  mkdir -p "$DIR"
  [ "$(id -u)" = 0 ] && chown "$USER_NAME" "$DIR"
  as_owner "$BIN/initdb" -D "$DIR/data" -U "$USER_NAME" --auth=trust -E UTF8 --no-locale >"$DIR.initdb.log" 2>&1 \
    || { cat "$DIR.initdb.log" >&2; exit 1; }
  log "initialised a cluster in $DIR/data"
fi

if ! as_owner "$BIN/pg_ctl" -D "$DIR/data" status >/dev/null 2>&1; then
  as_owner "$BIN/pg_ctl" -D "$DIR/data" -l "$DIR/server.log" -w -t 60 \
    -o "-c listen_addresses=127.0.0.1 -p $PORT -k $DIR -c fsync=off" start >&2 \
    || { cat "$DIR/server.log" >&2; exit 1; }
  log "server started on 127.0.0.1:$PORT"
fi

if ! as_owner "$BIN/psql" -h 127.0.0.1 -p "$PORT" -U "$USER_NAME" -d postgres -tAc \
     "SELECT 1 FROM pg_database WHERE datname = '$DB'" | grep -q 1; then
  as_owner "$BIN/createdb" -h 127.0.0.1 -p "$PORT" -U "$USER_NAME" "$DB" >&2
  log "created database $DB"
fi

echo "postgresql://$USER_NAME@127.0.0.1:$PORT/$DB"
