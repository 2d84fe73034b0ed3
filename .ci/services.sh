# Sourced by .ci/run (as root, on Debian): services for the tele-rehabilitation server tests.
#  * a local PostgreSQL server (Debian's packages), a test role and database, and
#    KINEGAIT_TEST_PG_URL pointing at it (tests/server/test_databases.py);
#  * Debian's chromium for the viewer's browser tests (tests/server/test_viewer_browser.py).
# Idempotent: installs only what is missing, starts the cluster only when it is down.
# It is sourced under `set -euo pipefail`, so every step either works or fails the run loudly.

kg_services() {
  local need=() ver port state
  if ! ls /usr/lib/postgresql/*/bin/postgres >/dev/null 2>&1; then need+=(postgresql); fi
  if ! command -v chromium >/dev/null 2>&1; then need+=(chromium); fi
  if [ "${#need[@]}" -gt 0 ]; then
    echo "services: apt-get install ${need[*]}"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    apt-get install -y -qq "${need[@]}" >/dev/null
  else
    echo "services: postgresql and chromium already installed"
  fi

  ver=$(ls /usr/lib/postgresql | sort -V | tail -n 1)
  if ! pg_lsclusters -h | awk -v v="$ver" '$1 == v && $2 == "main" {found = 1} END {exit !found}'; then
    echo "services: creating PostgreSQL $ver cluster 'main'"
    pg_createcluster "$ver" main >/dev/null
  fi
  state=$(pg_lsclusters -h | awk -v v="$ver" '$1 == v && $2 == "main" {print $4}')
  if [ "$state" != "online" ]; then
    echo "services: starting PostgreSQL $ver"
    pg_ctlcluster "$ver" main start
  else
    echo "services: PostgreSQL $ver already running"
  fi
  port=$(pg_lsclusters -h | awk -v v="$ver" '$1 == v && $2 == "main" {print $3}')

  local psql=(runuser -u postgres -- psql -p "$port" -v ON_ERROR_STOP=1 -qtA)
  if [ "$("${psql[@]}" -c "SELECT 1 FROM pg_roles WHERE rolname = 'kinegait_test'")" != "1" ]; then
    echo "services: creating role kinegait_test"
    "${psql[@]}" -c "CREATE ROLE kinegait_test LOGIN PASSWORD 'kinegait_test'"
  fi
  if [ "$("${psql[@]}" -c "SELECT 1 FROM pg_database WHERE datname = 'kinegait_test'")" != "1" ]; then
    echo "services: creating database kinegait_test"
    "${psql[@]}" -c "CREATE DATABASE kinegait_test OWNER kinegait_test"
  fi
  export KINEGAIT_TEST_PG_URL="postgresql://kinegait_test:kinegait_test@127.0.0.1:${port}/kinegait_test"
  echo "services: KINEGAIT_TEST_PG_URL=postgresql://kinegait_test:***@127.0.0.1:${port}/kinegait_test"
  echo "services: $(chromium --version 2>/dev/null | tail -n 1)"
}

kg_services
unset -f kg_services
