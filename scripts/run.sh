#!/usr/bin/env bash
# Main job: set up .venv if needed, then `russ-sim run` (extra arguments are passed on).
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/setup_env.sh"
exec russ-sim run "$@"
