#!/usr/bin/env bash
# Start a throw-away PostgreSQL server for the store tests and print its SQLAlchemy URL.
#
#   url=$(bash scripts/start-postgres.sh)        # start (or reuse) and print the URL
#   bash scripts/start-postgres.sh --stop        # stop it and delete its data directory
#
# The cluster lives in its own directory (ORBIT_PG_DIR, default /tmp/orbit-pg-$UID), listens
# on 127.0.0.1 only (ORBIT_PG_PORT, default 55432) with trust authentication, and has one
# database, orbit_test. It never touches the Debian "main" cluster. As root it runs the
# server as the `postgres` user (PostgreSQL refuses to run as root). fsync is off: the
# data is disposable, and the tests are about SQL behaviour, not crash durability.
# Everything but the URL goes to stderr, so `$(...)` captures just the URL.
set -euo pipefail

PGDIR="${ORBIT_PG_DIR:-/tmp/orbit-pg-$(id -u)}"
PORT="${ORBIT_PG_PORT:-55432}"
DB="${ORBIT_PG_DB:-orbit_test}"
DATA="$PGDIR/data"
LOG="$PGDIR/server.log"

bindir=""
if command -v pg_config >/dev/null 2>&1 && [ -x "$(pg_config --bindir)/initdb" ]; then
  bindir="$(pg_config --bindir)"
else
  for d in $(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V -r); do
    [ -x "$d/initdb" ] && { bindir="$d"; break; }
  done
fi
if [ -z "$bindir" ]; then
  echo "start-postgres: no PostgreSQL server binaries found (install the Debian 'postgresql' package: scripts/system-deps.sh)" >&2
  exit 1
fi

# Run a PostgreSQL binary as the unprivileged owner of the cluster.
as_owner() {
  if [ "$(id -u)" -eq 0 ]; then
    runuser -u postgres -- "$@"
  else
    "$@"
  fi
}

if [ "${1:-}" = "--stop" ]; then
  if [ -f "$DATA/PG_VERSION" ]; then
    as_owner "$bindir/pg_ctl" -D "$DATA" -m fast -w stop >&2 || true
  fi
  rm -rf "$PGDIR"
  exit 0
fi

if [ "$(id -u)" -eq 0 ] && ! id postgres >/dev/null 2>&1; then
  echo "start-postgres: running as root but there is no 'postgres' user to run the server as" >&2
  exit 1
fi

if ! as_owner "$bindir/pg_ctl" -D "$DATA" status >/dev/null 2>&1; then
  mkdir -p "$PGDIR"
  [ "$(id -u)" -eq 0 ] && chown postgres: "$PGDIR"
  if [ ! -f "$DATA/PG_VERSION" ]; then
    as_owner "$bindir/initdb" -D "$DATA" -U postgres --auth=trust -E UTF8 --locale=C.UTF-8 >&2 \
      || as_owner "$bindir/initdb" -D "$DATA" -U postgres --auth=trust -E UTF8 --locale=C >&2
  fi
  as_owner "$bindir/pg_ctl" -D "$DATA" -l "$LOG" -w -t 60 \
    -o "-c listen_addresses=127.0.0.1 -p $PORT -k $PGDIR -c fsync=off -c synchronous_commit=off -c full_page_writes=off" \
    start >&2 || { echo "start-postgres: server failed to start; log:" >&2; cat "$LOG" >&2; exit 1; }
fi

psql=("$bindir/psql" -h 127.0.0.1 -p "$PORT" -U postgres -X -q -t -A)
for _ in $(seq 1 30); do
  "${psql[@]}" -d postgres -c "select 1" >/dev/null 2>&1 && break
  sleep 1
done
if [ "$("${psql[@]}" -d postgres -c "select 1 from pg_database where datname = '$DB'")" != "1" ]; then
  "${psql[@]}" -d postgres -c "create database $DB" >&2
fi
echo "postgresql+psycopg://postgres@127.0.0.1:$PORT/$DB"
