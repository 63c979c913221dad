#!/usr/bin/env bash
# The README's main job on a small default: collect demos -> build a bank -> train RAEA and the
# retrieval-off baseline -> evaluate both in Meta-World -> report. Rerunning skips finished work.
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL=${MUJOCO_GL:-egl} HF_HUB_OFFLINE=1 TOKENIZERS_PARALLELISM=false
exec .venv/bin/raea reproduce metaworld --preset quick "$@"
