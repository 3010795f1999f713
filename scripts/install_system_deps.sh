#!/usr/bin/env bash
# Installs the Debian packages MuJoCo's headless renderer needs (EGL through Mesa, OSMesa as fallback)
# the C++ compiler torch.compile's CPU backend builds its kernels with (g++) and the browser the page's
# tests drive (chromium, through Playwright), when they are missing. The machines run as root; elsewhere it uses sudo if it can.
# While another apt-get or dpkg holds the package lock it waits (APT_LOCK_TIMEOUT seconds, default 300), then installs.
set -euo pipefail
pkgs=(libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0 libosmesa6 g++ chromium)
lock_timeout=${APT_LOCK_TIMEOUT:-300}
poll=${APT_LOCK_POLL:-5}
missing=()
for p in "${pkgs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
[ ${#missing[@]} -eq 0 ] && exit 0
echo "installing system packages: ${missing[*]}"
sudo=""
[ "$(id -u)" -ne 0 ] && command -v sudo >/dev/null && sudo="sudo"

# apt-get "$@", waiting up to $lock_timeout s in all for a lock another package manager holds: apt's own
# wait for the dpkg lock (DPkg::Lock::Timeout) and, for the locks it does not wait on (the package
# lists' during update), retries every $poll s.
apt_get() {
  local end=$((SECONDS + lock_timeout)) said="" out
  while true; do
    if out=$(DEBIAN_FRONTEND=noninteractive $sudo apt-get -o DPkg::Lock::Timeout="$lock_timeout" "$@" 2>&1); then
      return 0
    fi
    if grep -qiE "could not get lock|unable to (acquire|lock)|another process using it" <<<"$out" \
        && [ "$SECONDS" -lt "$end" ]; then
      [ -n "$said" ] || echo "waiting up to ${lock_timeout}s for another package manager to release its lock ..."
      said=1
      sleep "$poll"
      continue
    fi
    echo "$out" | tail -n 20 >&2
    [ "$SECONDS" -ge "$end" ] && echo "install_system_deps: the package lock was still held after ${lock_timeout}s" >&2
    return 1
  done
}

apt_get update -qq
apt_get install -y -qq "${missing[@]}"
