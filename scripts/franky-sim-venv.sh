#!/usr/bin/env bash
# Builds the separate virtual environment franky-sim runs in (it pins its own numpy and MuJoCo,
# which must not leak into the project's environment). Idempotent: prints the venv's python.
#   usage: scripts/franky-sim-venv.sh [VENV_DIR]   (default: .cache/franky-sim-venv)
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${1:-.cache/franky-sim-venv}"
VERSION="1.0.4"
PYTHON="${PYTHON:-python3}"
if [ -x "$VENV/bin/franky-sim" ] && "$VENV/bin/python" -c "import franky_sim, mujoco" 2>/dev/null; then
    echo "$VENV/bin/python"
    exit 0
fi
mkdir -p "$(dirname "$VENV")"
"$PYTHON" -m venv "$VENV" >&2
"$VENV/bin/python" -m pip install --quiet --disable-pip-version-check "franky-sim==$VERSION" >&2
"$VENV/bin/python" -c "import franky_sim, mujoco" >&2
echo "$VENV/bin/python"
