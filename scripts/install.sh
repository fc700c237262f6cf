#!/usr/bin/env bash
# Install everything facescan needs on a fresh Debian machine (run as root, or with sudo for apt).
# Mitsuba's LLVM variant needs Debian's libllvm19; without it facescan falls back to scalar_rgb (3x slower).
set -euo pipefail
cd "$(dirname "$0")/.."
SUDO=""; [ "$(id -u)" -ne 0 ] && command -v sudo >/dev/null && SUDO="sudo"
if command -v apt-get >/dev/null; then
  if ! ldconfig -p 2>/dev/null | grep -q 'libLLVM.so.19\|libLLVM-19'; then
    $SUDO apt-get update -qq
    $SUDO apt-get install -y -qq libllvm19 >/dev/null
  fi
fi
python3 -m pip install --quiet --disable-pip-version-check -e '.[test]'
