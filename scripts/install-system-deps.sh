#!/usr/bin/env bash
# Installs the Debian packages Coko-SLAM needs, and only when one is missing (so a second run is instant).
#   libusb-1.0-0   open3d-cpu links against it
#   libgomp1       OpenMP runtime for the native kernels and open3d
#   python3-venv   `python3 -m venv` on Debian
#   g++ cmake ninja-build   build the native extension
#   libgtest-dev   C++ unit tests (CTest)
set -euo pipefail
pkgs=(libusb-1.0-0 libgomp1 python3-venv g++ cmake ninja-build libgtest-dev)
missing=()
for p in "${pkgs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
[ ${#missing[@]} -eq 0 ] && exit 0
if [ "$(id -u)" -ne 0 ]; then
  echo "error: missing Debian packages: ${missing[*]}; install them (sudo apt-get install ${missing[*]}) and rerun" >&2
  exit 1
fi
echo "installing Debian packages: ${missing[*]}"
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq --no-install-recommends "${missing[@]}"
