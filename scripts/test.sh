#!/usr/bin/env bash
# Quick start 2: install (first time) and run the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# Two worker processes (TEST_WORKERS=0: one process, no workers), each test module kept in one
# worker so that its module-scoped fixtures are built once: 8 min 52 s to 11 min 16 s on 2 idle cores against
# 11 min 32 s in one process (the suite is mostly compiling, which one process does not keep
# both cores busy with).
exec .venv/bin/python -m pytest -q -n "${TEST_WORKERS:-2}" --dist loadscope "$@"
