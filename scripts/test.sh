#!/usr/bin/env bash
# One command: set up and run every test (unit, service and end-to-end on loopback).
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh redis-server
./scripts/lint.sh
# the distributed tests need a real Redis: a private one on a spare port, gone when the tests end
redis_dir=$(mktemp -d)
redis_port=$(.venv/bin/python -c "import socket; s = socket.socket(); s.bind(('127.0.0.1', 0)); print(s.getsockname()[1])")
redis-server --daemonize yes --port "$redis_port" --bind 127.0.0.1 --save '' --pidfile "$redis_dir/redis.pid" >/dev/null
trap 'kill "$(cat "$redis_dir/redis.pid" 2>/dev/null)" 2>/dev/null; rm -rf "$redis_dir"' EXIT
export VLOC_TEST_REDIS_URL="redis://127.0.0.1:$redis_port/0"
.venv/bin/python -m pytest "$@"
