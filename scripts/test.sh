#!/usr/bin/env bash
# Run the test suite (sets up .venv on first use). Extra arguments go to pytest; with test
# files or folders among them, only those run (default: all of test/).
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
paths=(test)
for arg in "$@"; do
  case "$arg" in
    -*) ;;
    *) if [ -e "${arg%%::*}" ]; then paths=(); fi ;;
  esac
done
exec "$VENV_PY" -m pytest -q "${paths[@]}" "$@"
