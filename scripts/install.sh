#!/usr/bin/env bash
# Install everything facescan needs on a fresh Debian machine (run as root, or with sudo for apt).
# Mitsuba's LLVM variant needs Debian's libllvm19; without it facescan falls back to scalar_rgb (3x slower).
set -euo pipefail
cd "$(dirname "$0")/.."
SUDO=""; [ "$(id -u)" -ne 0 ] && command -v sudo >/dev/null && SUDO="sudo"
# Debian packages: libllvm19 (Mitsuba's LLVM variant); Xvfb, xwd and GL (the HDMI projector's tests);
# the AVR toolchain and simavr (the controller firmware, built and run on a simulated board: firmware/);
# PostgreSQL (the shared gallery store; the tests start a throwaway server of their own).
APT_PACKAGES="libllvm19 xvfb x11-apps libgl1 libgl1-mesa-dri
  gcc-avr avr-libc binutils-avr avrdude simavr libsimavr-dev libelf-dev pkg-config make gcc
  postgresql"
if command -v apt-get >/dev/null; then
  missing=""
  for package in $APT_PACKAGES; do
    dpkg -s "$package" >/dev/null 2>&1 || missing="$missing $package"
  done
  if [ -n "$missing" ]; then
    $SUDO apt-get update -qq
    $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $missing >/dev/null
  fi
fi
python3 -m pip install --quiet --disable-pip-version-check -e '.[test]'
