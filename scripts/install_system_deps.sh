#!/usr/bin/env bash
# Installs the Debian packages MuJoCo's headless renderer needs (EGL through Mesa, OSMesa as fallback)
# the C++ compiler torch.compile's CPU backend builds its kernels with (g++) and the browser the page's
# tests drive (chromium, through Playwright), when they are missing. The machines run as root; elsewhere it uses sudo if it can.
set -euo pipefail
pkgs=(libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0 libosmesa6 g++ chromium)
missing=()
for p in "${pkgs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
[ ${#missing[@]} -eq 0 ] && exit 0
echo "installing system packages: ${missing[*]}"
sudo=""
[ "$(id -u)" -ne 0 ] && command -v sudo >/dev/null && sudo="sudo"
$sudo apt-get update -qq
DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq "${missing[@]}" >/dev/null
