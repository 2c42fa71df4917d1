#!/usr/bin/env bash
# Installs what the cross builds need: Debian's cross C compilers (tract-linalg assembles its
# kernels with them), qemu-user (to run the ARM binaries on x86), `file`, GNU `time` (the e2e
# tests measure a child's peak memory with it), and the Rust targets.
set -euo pipefail
SUDO=""
[ "$(id -u)" -ne 0 ] && SUDO="sudo"
need=()
for p in qemu-user qemu-system-arm gcc-aarch64-linux-gnu gcc-arm-linux-gnueabihf libc6-dev-armhf-cross musl-tools file time; do
  dpkg -s "$p" >/dev/null 2>&1 || need+=("$p")
done
if [ ${#need[@]} -gt 0 ]; then
  $SUDO apt-get update -qq
  $SUDO apt-get install -y -qq --no-install-recommends "${need[@]}"
fi
rustup target add aarch64-unknown-linux-musl armv7-unknown-linux-gnueabihf x86_64-unknown-linux-musl thumbv7em-none-eabihf >/dev/null
