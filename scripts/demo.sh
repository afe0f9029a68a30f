#!/usr/bin/env bash
# Quick start 1: install (first time) and run the main job on the embedded small default.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/teleop-jax demo "$@"
