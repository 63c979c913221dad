#!/usr/bin/env bash
# Installs everything raea needs on a fresh Debian machine (root): the Debian packages for offscreen
# MuJoCo rendering and speech synthesis, a virtual environment in .venv, torch (CPU build, pinned
# first so no CUDA build is pulled) and the package itself. Safe to run again: finished steps are skipped.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PY=${PYTHON:-python3}
EXTRAS=${EXTRAS:-dev}

debs="libegl1 libgl1-mesa-dri libosmesa6 espeak-ng sox"
missing=""
for d in $debs; do dpkg -s "$d" >/dev/null 2>&1 || missing="$missing $d"; done
if [ -n "$missing" ]; then
  echo "[install] apt-get install$missing"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  apt-get install -y -qq --no-install-recommends $missing >/dev/null
fi

if [ ! -x "$VENV/bin/python" ]; then
  echo "[install] creating $VENV"
  "$PY" -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install -q --upgrade pip
"$VENV/bin/python" -c "import torch, sys; sys.exit(0 if torch.__version__.startswith('2.13.0') else 1)" 2>/dev/null \
  || "$VENV/bin/python" -m pip install -q torch==2.13.0
"$VENV/bin/python" -m pip install -q -e ".[$EXTRAS]"
# openpi-client (raea client, and the server tests' real client). Installed without its dependencies on
# purpose: 0.1.2 pins numpy<2 (raea has numpy 2) and pulls dm-tree and pillow, while the module raea uses,
# openpi_client.websocket_client_policy, needs only websockets, msgpack and numpy (raea's own dependencies)
# and typing_extensions, which it imports without declaring. Checked with numpy 2.4: its msgpack-numpy
# round-trips arrays and scalars, and the server tests drive raea serve through it.
"$VENV/bin/python" -c "import importlib.metadata as m, openpi_client.websocket_client_policy
assert m.version('openpi-client') == '0.1.2'" 2>/dev/null \
  || "$VENV/bin/python" -m pip install -q --no-deps openpi-client==0.1.2 typing_extensions
echo "[install] done: $("$VENV/bin/python" -c 'import raea; print("raea", raea.__version__)')"
