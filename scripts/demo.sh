#!/usr/bin/env bash
# One command: set up, generate the demo town map, serve it on http://127.0.0.1:8000 and print
# an example request that localizes a demo photo.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
exec .venv/bin/vloc demo "$@"
