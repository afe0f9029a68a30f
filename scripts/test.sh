#!/usr/bin/env bash
# Quick start 2: install (first time) and run the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# Two worker processes (TEST_WORKERS=0: one process, no workers), each test module kept in one
# worker so that its module-scoped fixtures are built once, each worker on a core of its own
# (tests/conftest.py, which also makes compiling cheaper, since the suite is mostly compiling: no
# LLVM optimisation, XLA:CPU's older emitters, one compilation cache shared by the workers).
# The slowest modules go first (tests/conftest.py), in that order (--no-loadscope-reorder).
# Measured on 2 idle cores in a fresh clone, 2026-12-20: 8 min 46 s (289 tests; 10 min 35 s for 288
# that morning in xdist's order, with a 40 s adjoint case since dropped).
# The lint first (ruff, configured in pyproject.toml; .pre-commit-config.yaml runs the same check).
.venv/bin/ruff check .
exec .venv/bin/python -m pytest -q -n "${TEST_WORKERS:-2}" --dist loadscope --no-loadscope-reorder "$@"
