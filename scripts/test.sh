#!/usr/bin/env bash
# The whole test suite, from a fresh machine: installs what is missing (the project, Chromium,
# PostgreSQL), starts a throwaway PostgreSQL server on 127.0.0.1, runs pytest, stops the server.
# Usage: ./scripts/test.sh [pytest args...]   (without arguments it also runs the 10 s load benchmark)
set -euo pipefail
cd "$(dirname "$0")/.."
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 PYTHONUNBUFFERED=1

need_apt=()
[ -x /usr/bin/chromium ] || need_apt+=(chromium)
if ! ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1; then need_apt+=(postgresql); fi
if [ ${#need_apt[@]} -gt 0 ]; then
  echo "installing ${need_apt[*]} (apt)" >&2
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need_apt[@]}" >/dev/null
fi

# torch first, pinned: 2.13.0 is the CPU build on disk; an unpinned one pulls a CUDA build.
python -c "import torch" 2>/dev/null || python -m pip install -q "torch==2.13.0"
python -c "import backend, pytest, playwright, dtaidistance, schemathesis, mypy" 2>/dev/null && pip show -q tlfd >/dev/null 2>&1 \
  || python -m pip install -q -e ".[test]"

# A throwaway PostgreSQL for the tests marked `postgres`, unless one is given.
pg_pid=""
pg_dir=""
pg_bin=""
run_pg() { if [ "$(id -u)" = 0 ]; then runuser -u postgres -- "$@"; else "$@"; fi; }
cleanup() {
  if [ -n "$pg_pid" ]; then
    run_pg "$pg_bin/pg_ctl" -D "$pg_dir/data" stop -m fast >/dev/null 2>&1 || kill "$pg_pid" 2>/dev/null || true
    wait "$pg_pid" 2>/dev/null || true
  fi
  if [ -n "$pg_dir" ]; then rm -rf "$pg_dir"; fi
}
trap cleanup EXIT
if [ -z "${TLFD_TEST_POSTGRES_URL:-}" ]; then
  pg_bin=$(dirname "$(ls /usr/lib/postgresql/*/bin/initdb | sort -V | tail -n 1)")
  pg_dir=$(mktemp -d /tmp/tlfd-pg.XXXXXX)
  pg_port=$(python -c "import socket; s=socket.socket(); s.bind(('127.0.0.1',0)); print(s.getsockname()[1])")
  [ "$(id -u)" = 0 ] && chown postgres "$pg_dir"
  run_pg "$pg_bin/initdb" -D "$pg_dir/data" -U tlfd --auth=trust -E UTF8 >/dev/null
  run_pg "$pg_bin/postgres" -D "$pg_dir/data" -h 127.0.0.1 -p "$pg_port" -k "$pg_dir" -c fsync=off >"$pg_dir/log" 2>&1 &
  pg_pid=$!
  for _ in $(seq 1 50); do
    "$pg_bin/pg_isready" -q -h 127.0.0.1 -p "$pg_port" && break
    sleep 0.2
  done
  "$pg_bin/createdb" -h 127.0.0.1 -p "$pg_port" -U tlfd tlfd_test
  export TLFD_TEST_POSTGRES_URL="postgresql+psycopg://tlfd@127.0.0.1:$pg_port/tlfd_test"
  echo "PostgreSQL for tests: $TLFD_TEST_POSTGRES_URL (pid $pg_pid)" >&2
fi

ruff check .
python -m mypy  # backend/ and robot_bridge/ ([tool.mypy] in pyproject.toml)
python -m pytest "$@"

# The full run (no pytest arguments, as CI runs it) ends with a short load run: 20 suggestion
# clients (consoles), two requests a second each for 10 s, against the real service once it
# is warm; any failed request fails the run. Its figures are printed, not asserted
# (benchmarks/bench_load.py).
if [ $# -eq 0 ]; then
  python benchmarks/bench_load.py --seconds 10 --clients 20 --rate 2
fi
