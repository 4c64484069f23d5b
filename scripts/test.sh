#!/usr/bin/env bash
# Set up (idempotent, quick when already done), lint the tree (ruff, rules in pyproject.toml), then
# run the test suite. Extra arguments go to pytest. Exit status: pytest's, else ruff's.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh
lint=0
.venv/bin/ruff check . || lint=$?
.venv/bin/python -m pytest -q tests "$@" || exit $?
[ "$lint" -eq 0 ] || echo "ruff check . found problems (above); the tests passed" >&2
exit "$lint"
