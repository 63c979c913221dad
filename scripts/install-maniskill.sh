#!/usr/bin/env bash
# Installs the ManiSkill3 suite on a fresh Debian 12 machine (root), beside the main install:
#   1. software Vulkan for SAPIEN: Mesa 25's lavapipe from bookworm-backports, unpacked into
#      .maniskill/lavapipe (Debian 12's own Mesa 22 lavapipe fails). Nothing of the system's Mesa changes:
#      MuJoCo keeps rendering with the Mesa 22 that scripts/install.sh installs, and raea points SAPIEN at
#      this private driver itself (raea.sim.maniskill.runtime).
#   2. .venv-maniskill: raea with the `maniskill` extra (mani-skill 3.0.1, numpy < 2 for its motion
#      planner, mplib). Every raea command works there; the ManiSkill ones work only there.
# Safe to run again: finished steps are skipped.
set -euo pipefail
cd "$(dirname "$0")/.."
LVP=.maniskill/lavapipe
MESA=25.0.7-2~bpo12+1
DRM=2.4.123-1~bpo12+1

debs="libvulkan1 libllvm15"
missing=""
for d in $debs; do dpkg -s "$d" >/dev/null 2>&1 || missing="$missing $d"; done
if [ -n "$missing" ]; then
  echo "[install-maniskill] apt-get install$missing"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  apt-get install -y -qq --no-install-recommends $missing >/dev/null
fi

if [ ! -f "$LVP/icd.json" ]; then
  echo "[install-maniskill] Mesa $MESA lavapipe (bookworm-backports) -> $LVP"
  tmp=$(mktemp -d)
  trap 'rm -rf "$tmp"' EXIT
  mkdir -p "$tmp/parts" "$tmp/lists/partial" "$tmp/cache/archives/partial" "$tmp/debs"
  cat > "$tmp/parts/backports.sources" <<EOF
Types: deb
URIs: http://deb.debian.org/debian
Suites: bookworm-backports
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
EOF
  apt_opts=(-o "Dir::Etc::sourcelist=/dev/null" -o "Dir::Etc::sourceparts=$tmp/parts"
            -o "Dir::State::lists=$tmp/lists" -o "Dir::Cache=$tmp/cache" -o "APT::Sandbox::User=root")
  apt-get "${apt_opts[@]}" update -qq
  (cd "$tmp/debs" && apt-get "${apt_opts[@]}" download -qq \
    "mesa-vulkan-drivers=$MESA" "libdrm2=$DRM" "libdrm-amdgpu1=$DRM")
  rm -rf "$LVP.partial" && mkdir -p "$LVP.partial"
  for f in "$tmp"/debs/*.deb; do dpkg -x "$f" "$LVP.partial/root"; done
  lib="$LVP.partial/root/usr/lib/x86_64-linux-gnu"
  [ -f "$lib/libvulkan_lvp.so" ] || { echo "[install-maniskill] no libvulkan_lvp.so in $MESA" >&2; exit 1; }
  mv "$lib" "$LVP.partial/lib" && rm -rf "$LVP.partial/root"
  # the driver by absolute path, written last: its presence marks a finished unpack
  printf '{"file_format_version": "1.0.0", "ICD": {"library_path": "%s", "api_version": "1.4.305"}}\n' \
    "$(pwd)/$LVP/lib/libvulkan_lvp.so" > "$LVP.partial/icd.json"
  rm -rf "$LVP" && mv "$LVP.partial" "$LVP"
fi

VENV=.venv-maniskill EXTRAS=dev,maniskill bash scripts/install.sh
MUJOCO_GL=egl .venv-maniskill/bin/python -c "import raea.sim.maniskill.runtime as r; r.check()"
