#!/usr/bin/env bash
# Sets up a virtual environment (first run only), the system tools some tests use
# (deploy/test-deps.sh), lints the tree (ruff, config in pyproject.toml: a finding fails the
# run before any test) and runs the whole test suite.
# pytest's exit code 5 ("no tests ran") is turned into a failure on purpose.
set -euo pipefail
cd "$(dirname "$0")/.."
./deploy/setup.sh
./deploy/test-deps.sh
. .venv/bin/activate
ruff check --no-cache .
set +e
python -m pytest -q "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then echo "no tests ran: failing" >&2; exit 1; fi
exit "$rc"
