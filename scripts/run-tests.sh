#!/usr/bin/env bash
# The whole test suite. pytest exit code 5 ("no tests collected") is a failure here:
# a suite that runs nothing must not pass.
set -uo pipefail
cd "$(dirname "$0")/.."
start=$(date +%s)
.venv/bin/ruff check . || { echo "run-tests: ruff found problems" >&2; exit 1; }
.venv/bin/pytest "$@"
rc=$?
if [ $rc -eq 5 ]; then
  echo "run-tests: pytest collected no tests — treating as failure" >&2
  exit 1
fi
echo "run-tests: pytest exit $rc after $(( $(date +%s) - start )) s"
exit $rc
