#!/bin/sh
# Installs what building, flashing and simulating the firmware needs (Debian/Ubuntu):
# the AVR toolchain, avrdude, and simavr with its library and headers for the harness.
# Run as root; safe to run again (apt-get skips what is installed).
set -eu

if [ "$(id -u)" -ne 0 ]; then
    echo "install-deps.sh: run as root (apt-get install)" >&2
    exit 1
fi

PACKAGES="gcc-avr avr-libc binutils-avr avrdude simavr libsimavr-dev libelf-dev pkg-config make gcc"

missing=""
for package in $PACKAGES; do
    dpkg-query -W -f='${Status}' "$package" 2>/dev/null | grep -q "install ok installed" || missing="$missing $package"
done
if [ -z "$missing" ]; then
    echo "install-deps.sh: all installed"
    exit 0
fi

export DEBIAN_FRONTEND=noninteractive
apt-get update -q
# shellcheck disable=SC2086
apt-get install -y -q --no-install-recommends $missing
