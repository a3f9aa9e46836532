#!/usr/bin/env bash
# Run the test suite (sets up .venv on first use) on two pytest-xdist workers (-n 0: in this
# process). Extra arguments go to pytest; with test files or folders among them, only those
# run (default: all of test/).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck source=setup_env.sh
MANIP_OBSERVER_DEV=1
source "$ROOT/scripts/setup_env.sh"
cd "$ROOT"
# Isolate ROS traffic: a random domain per session, localhost-only discovery.
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-$((RANDOM % 102))}"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export MPLBACKEND=Agg
# one BLAS thread per process: two workers (and the nodes they start) already fill the two
# cores, and a threaded OpenBLAS on the package's small matrices only waits for its threads
export OPENBLAS_NUM_THREADS="${OPENBLAS_NUM_THREADS:-1}"
paths=(test)
for arg in "$@"; do
  case "$arg" in
    -*) ;;
    *) if [ -e "${arg%%::*}" ]; then paths=(); fi ;;
  esac
done
# two workers for the machine's two cores; each test file stays on one worker (its module
# fixtures are built once)
exec "$VENV_PY" -m pytest -q -n "${MANIP_OBSERVER_TEST_WORKERS:-2}" --dist loadfile \
  "${paths[@]}" "$@"
