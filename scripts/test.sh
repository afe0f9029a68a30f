#!/usr/bin/env bash
# Quick start 2: install (first time) and run the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# Two worker processes (TEST_WORKERS=0: one process, no workers), each test module kept in one
# worker so that its module-scoped fixtures are built once, each worker on a core of its own
# (tests/conftest.py, which also makes compiling cheaper, since the suite is mostly compiling: no
# LLVM optimisation, XLA:CPU's older emitters, one compilation cache shared by the workers).
# Measured on 2 idle cores, 2026-12-20: 10 min 35 s (288 tests; 9 min 48 s with 290; 2026-12-19, 260: 6.5-7.5 min).
exec .venv/bin/python -m pytest -q -n "${TEST_WORKERS:-2}" --dist loadscope --no-loadscope-reorder "$@"
