#!/usr/bin/env bash
# Create or refresh the virtual environment at .venv (sourced by run.sh and test.sh).
# - installs the system library open3d needs (libusb-1.0) when it is missing (apt, as root or via sudo);
# - installs torch==2.13.0 first (the CPU wheel; a looser pin pulls a multi-GB CUDA build);
# - reinstalls the package only when pyproject.toml changed since the last install.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
PY="${PYTHON:-python3}"

if ! ldconfig -p 2>/dev/null | grep -q "libusb-1.0.so.0"; then
  echo "[setup] installing libusb-1.0-0 (needed by open3d)" >&2
  SUDO=""
  [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  if command -v apt-get >/dev/null 2>&1; then
    $SUDO apt-get update -qq && $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
  else
    echo "[setup] ERROR: libusb-1.0 is missing and apt-get is not available; install libusb-1.0 with your OS package manager" >&2
    exit 1
  fi
fi

if [ ! -x "$VENV/bin/python" ]; then
  echo "[setup] creating $VENV" >&2
  "$PY" -m venv "$VENV"
fi

STAMP="$VENV/.russ_sim_installed"
WANT="$(sha256sum "$ROOT/pyproject.toml" | cut -d' ' -f1)"
if [ ! -f "$STAMP" ] || [ "$(cat "$STAMP")" != "$WANT" ]; then
  echo "[setup] installing russ_sim and its dependencies into $VENV (first time: several minutes)" >&2
  "$VENV/bin/python" -m pip install -q --upgrade pip >/dev/null
  "$VENV/bin/python" -m pip install -q "torch==2.13.0"
  "$VENV/bin/python" -m pip install -q -e "$ROOT[test]"
  echo "$WANT" > "$STAMP"
fi
export PATH="$VENV/bin:$PATH"
# Headless rendering: EGL works on Mesa without a display.
if [ -z "${DISPLAY:-}" ] && [ -z "${MUJOCO_GL:-}" ]; then export MUJOCO_GL=egl; fi
