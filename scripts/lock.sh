#!/usr/bin/env bash
# Regenerate constraints.txt, the exact version of every Python dependency, from the
# requirements files (uv's resolver, for CPython 3.11 on x86_64 Linux). Versions already in
# constraints.txt are kept where they still satisfy the requirements; `scripts/lock.sh
# --upgrade` (or --upgrade-package NAME) moves them. Extra arguments go to `uv pip compile`.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
UV_VERSION=0.13.15
if command -v uv >/dev/null 2>&1; then
  UV=uv
else
  tools="$(mktemp -d)"
  trap 'rm -rf "$tools"' EXIT
  python3 -m venv "$tools/venv"
  "$tools/venv/bin/python" -m pip install -q --disable-pip-version-check "uv==$UV_VERSION"
  UV="$tools/venv/bin/uv"
fi
"$UV" pip compile requirements-tools.txt requirements-ros.txt requirements.txt \
  requirements-dev.txt --python-version 3.11 --annotation-style line \
  --custom-compile-command 'scripts/lock.sh' -o constraints.txt "$@"
