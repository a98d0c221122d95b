#!/usr/bin/env bash
# Installs the Debian packages rollscan's build needs, when they are missing:
#   libclang-dev  bindgen (used by the v4l crate's V4L2 bindings) loads libclang at build time
#   pkg-config    used by -sys crates to find system libraries
# Set ROLLSCAN_SETUP_FORCE=1 to install even when dpkg reports them present (CI does, so a
# missing step cannot hide behind a machine that already has the packages).
set -euo pipefail
packages=(libclang-dev pkg-config)
missing=()
for p in "${packages[@]}"; do
  if [ "${ROLLSCAN_SETUP_FORCE:-0}" = 1 ] || ! dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed"; then
    missing+=("$p")
  fi
done
[ ${#missing[@]} -eq 0 ] && exit 0
if ! command -v apt-get >/dev/null; then
  echo "setup: please install ${missing[*]} (or your distribution's libclang) and retry" >&2
  exit 1
fi
sudo=""
[ "$(id -u)" -eq 0 ] || sudo="sudo"
echo "setup: installing ${missing[*]}" >&2
$sudo apt-get update -qq
DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
