#!/usr/bin/env bash
# Idempotent set-up: a .venv in the repo with gaitopt installed (editable) and pytest.
# pip's chatter goes to .venv/setup.log; it is printed only when the install fails.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ ! -x .venv/bin/python ]; then
    python3 -m venv .venv
fi
stamp=.venv/.gaitopt-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    echo "setting up .venv (first run, or pyproject.toml changed) ..." >&2
    if ! { .venv/bin/python -m pip install --upgrade pip && .venv/bin/python -m pip install -e ".[test]"; } \
            > .venv/setup.log 2>&1; then
        tail -n 40 .venv/setup.log >&2
        echo "deploy/setup.sh: installing gaitopt into .venv failed (full log: .venv/setup.log)" >&2
        exit 1
    fi
    touch "$stamp"
fi
