#!/usr/bin/env bash
# Build a static `dv` for one board.
#
#   targets/build.sh BOARD [full|drone] [PROFILE]
#
# BOARD: jetson-orin | pi5 | pi4 | armv7 | x86_64 (see targets/README.md). `full` loads ONNX
# and NNEF bundles, `drone` NNEF only (no protobuf). PROFILE: release (default, LTO) or ci
# (release without LTO: what CI uses, much faster to build) or drone (release, stripped,
# panic=abort, size-optimised outside the numeric crates). Prints the binary's path last.
# Needs the cross toolchains: targets/setup.sh installs them.
set -euo pipefail
cd "$(dirname "$0")/.."
board=${1:?usage: targets/build.sh BOARD [full|drone] [PROFILE]}
flavour=${2:-full}
profile=${3:-release}

case "$board" in
  # Cortex-A78AE: ARMv8.2-A with FP16 arithmetic and dot product.
  jetson-orin) triple=aarch64-unknown-linux-musl; cpu=cortex-a78ae; cc=aarch64-linux-gnu-gcc; linker=rust-lld ;;
  # Cortex-A76: ARMv8.2-A with FP16 and dot product.
  pi5) triple=aarch64-unknown-linux-musl; cpu=cortex-a76; cc=aarch64-linux-gnu-gcc; linker=rust-lld ;;
  # Cortex-A72: ARMv8.0-A, no FP16 arithmetic (f16 is storage only there).
  pi4) triple=aarch64-unknown-linux-musl; cpu=cortex-a72; cc=aarch64-linux-gnu-gcc; linker=rust-lld ;;
  # 32-bit Raspberry Pi OS on a Pi 2 v1.2 / 3 / Zero 2 (Cortex-A53 in AArch32, NEON, VFPv4).
  # glibc target linked statically: rustup's mirror here has no armv7 musl standard library.
  armv7) triple=armv7-unknown-linux-gnueabihf; cpu=cortex-a53; cc=arm-linux-gnueabihf-gcc; linker=arm-linux-gnueabihf-gcc ;;
  # Any x86_64 Linux (the static build users copy around; also the CI reference).
  # musl-gcc (Debian's musl-tools) compiles mimalloc against musl's headers.
  x86_64) triple=x86_64-unknown-linux-musl; cpu=x86-64-v2; cc=musl-gcc; linker= ;;
  *) echo "unknown board '$board' (jetson-orin, pi5, pi4, armv7, x86_64)" >&2; exit 2 ;;
esac

case "$flavour" in
  full) features=() ;;
  drone) features=(--no-default-features) ;;
  *) echo "flavour must be full or drone" >&2; exit 2 ;;
esac

up=$(echo "$triple" | tr 'a-z-' 'A-Z_')
lo=$(echo "$triple" | tr '-' '_')
# tract-linalg assembles its kernels with the target's C compiler.
export "CC_${lo}=$cc"
[ -n "$linker" ] && export "CARGO_TARGET_${up}_LINKER=$linker"
rustflags="-C target-cpu=$cpu -C target-feature=+crt-static"
if [ "$board" = armv7 ]; then
  # GNU ld mislinks a static armv7 binary whose .text passes 16 MiB (Thumb-2 branch range):
  # it dies at start-up (targets/README.md). rust-lld, driven by the same gcc, inserts the
  # range-extension thunks. rustup ships it with an `ld.lld` wrapper in gcc-ld/.
  gcc_ld="$(rustc --print sysroot)/lib/rustlib/$(rustc -vV | sed -n 's/^host: //p')/bin/gcc-ld"
  rustflags="$rustflags -C link-arg=-fuse-ld=lld -C link-arg=-B$gcc_ld"
fi
export "CARGO_TARGET_${up}_RUSTFLAGS=$rustflags"
cargo build -q --profile "$profile" -p dv-cli --target "$triple" "${features[@]}"
dir=${CARGO_TARGET_DIR:-target}
echo "$dir/$triple/$profile/dv"
