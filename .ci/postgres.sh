# Sourced by .ci/run: a throwaway PostgreSQL cluster for the registry tests.
# pg_up installs Debian's server if needed, starts a cluster in a temp folder listening on
# 127.0.0.1 (and a unix socket in that folder) and exports LABKIT_TEST_POSTGRES_URL;
# pg_down stops it and removes the folder. Without a server the PostgreSQL tests skip, saying so.

pg_bin() { ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -1; }

pg_up() {
  if [ -z "$(pg_bin)" ]; then
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq postgresql >/dev/null) \
      || { echo "warning: postgresql could not be installed; the registry's PostgreSQL tests will skip"; return 0; }
  fi
  local bin; bin="$(pg_bin)"
  PG_TMP="$(mktemp -d /tmp/labkit-pg.XXXXXX)"
  local port; port="$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')"
  local as=()
  if [ "$(id -u)" = 0 ]; then chown postgres "$PG_TMP"; as=(runuser -u postgres --); fi
  if "${as[@]}" "$bin/initdb" -D "$PG_TMP/data" -U labkit -A trust --no-sync >"$PG_TMP/initdb.log" 2>&1 \
     && "${as[@]}" "$bin/pg_ctl" -D "$PG_TMP/data" -l "$PG_TMP/server.log" -w -t 60 \
          -o "-c listen_addresses=127.0.0.1 -p $port -k $PG_TMP -c fsync=off" start >/dev/null; then
    export LABKIT_TEST_POSTGRES_URL="postgresql+psycopg://labkit@127.0.0.1:$port/postgres"
    PG_AS="${as[*]}"
    echo "PostgreSQL $("$bin/postgres" --version | awk '{print $3}') on 127.0.0.1:$port for the registry tests"
  else
    echo "warning: the PostgreSQL test cluster did not start; the registry's PostgreSQL tests will skip"
    cat "$PG_TMP/initdb.log" "$PG_TMP/server.log" 2>/dev/null | tail -5
  fi
}

pg_down() {
  [ -n "${PG_TMP:-}" ] || return 0
  [ -d "$PG_TMP/data" ] && ${PG_AS:-} "$(pg_bin)/pg_ctl" -D "$PG_TMP/data" -m fast -w stop >/dev/null 2>&1
  rm -rf "$PG_TMP"
}
