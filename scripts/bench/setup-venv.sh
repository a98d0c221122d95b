#!/usr/bin/env bash
# The peer benchmark's environment (scripts/bench/peers.py): a venv with the pinned peers.
# Open3D's wheel needs libusb and libgomp from Debian. Usage: scripts/bench/setup-venv.sh [VENV]
set -euo pipefail
venv="${1:-.venv-bench}"
need=()
for lib in libusb-1.0.so.0 libgomp.so.1; do
    ldconfig -p | grep -q "$lib" || need+=("$lib")
done
if [ "${#need[@]}" -gt 0 ]; then
    sudo=""; [ "$(id -u)" -eq 0 ] || sudo="sudo"
    $sudo apt-get install -y libusb-1.0-0 libgomp1
fi
python3 -m venv "$venv"
"$venv/bin/pip" install --quiet \
    numpy==2.4.6 scipy==1.17.1 opencv-python-headless==5.1.0.95 open3d==0.20.0 plyfile==1.1.5
echo "peers installed in $venv: $venv/bin/python scripts/bench/peers.py"
