#!/usr/bin/env bash
# One command: set up and run every test (unit, service and end-to-end on loopback).
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
exec .venv/bin/python -m pytest "$@"
