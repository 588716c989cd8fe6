#!/usr/bin/env bash
# The habits that keep the architecture (docs/architecture.md): ruff lint and format, and the
# import-linter contracts in pyproject.toml (layers that only point down, a torch-free gateway).
set -euo pipefail
cd "$(dirname "$0")/.."
.venv/bin/ruff check --quiet .
.venv/bin/ruff format --check --quiet .
if ! report=$(.venv/bin/lint-imports --no-cache 2>&1); then
  echo "$report" >&2
  exit 1
fi
echo "$report" | grep -E " KEPT$" | sed 's/^/lint: /'
echo "lint: ruff clean, import contracts kept"
