#!/usr/bin/env bash
# Create the project venv and install the pinned stack (requirements.lock) + the project.
set -euo pipefail
PYTHON=${PYTHON:-python3}
VENV=${VENV:-.venv}
ver=$("$PYTHON" -c 'import sys; print("%d.%d" % sys.version_info[:2])')
if [ "$ver" != "3.11" ]; then
  echo "setup: Python 3.11 is required, $PYTHON is $ver" >&2; exit 1
fi
[ -x "$VENV/bin/python" ] || "$PYTHON" -m venv "$VENV"
"$VENV/bin/python" -m pip install -q --upgrade pip
echo "setup: installing pinned packages from requirements.lock (first time: ~1 min)"
"$VENV/bin/pip" install -q -r requirements.lock
"$VENV/bin/pip" install -q --no-deps --no-build-isolation -e .
echo "setup: done ($("$VENV/bin/python" --version))"
