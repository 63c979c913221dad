#!/usr/bin/env bash
# The README's main job on a small default: collect demos -> (bank -> train -> evaluate -> report as the
# later stages land). Resumable: rerunning skips finished work.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-out/quickstart}
RAEA=.venv/bin/raea
mkdir -p "$OUT"
$RAEA collect metaworld --tasks drawer-open-v3 --episodes 5 --cameras corner,topview --size 128 --out "$OUT/demos" --seed 0
$RAEA data info "$OUT/demos"
