#!/usr/bin/env bash
# Test suite: set up .venv if needed, then pytest on 2 workers (extra arguments are passed on).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$ROOT/scripts/setup_env.sh"
cd "$ROOT"
exec python -m pytest -n 2 "$@"
