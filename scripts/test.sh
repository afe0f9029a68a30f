#!/usr/bin/env bash
# Quick start 2: install (first time) and run the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# Two worker processes (TEST_WORKERS=0: one process, no workers), each test module kept in one
# worker so that its module-scoped fixtures are built once, each worker on a core of its own
# (tests/conftest.py, which also compiles without LLVM's optimisation: the suite is mostly
# compiling). Measured on 2 cores, 2026-12-17: 6 min 50 s (259 tests); 2026-12-18, a slower day: 9 min 13 s.
exec .venv/bin/python -m pytest -q -n "${TEST_WORKERS:-2}" --dist loadscope "$@"
