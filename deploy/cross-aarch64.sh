#!/usr/bin/env bash
# Builds the onboard binary for aarch64-unknown-linux-gnu (Jetson-class boards) with Debian's
# cross toolchain, into target/cross/aarch64-unknown-linux-gnu/onboard/flight (the `onboard`
# profile: release with LTO, stripped).
#
#   deploy/cross-aarch64.sh [--profile onboard|release]
#
# `--profile release` builds faster, into .../release/flight (stripped here too);
# scripts/qemu_mission.sh takes the same option.
#
# One-time setup (Debian 12, as root):
#   dpkg --add-architecture arm64 && apt-get update
#   apt-get install rustc-web cargo-web libstd-rust-web-dev:arm64 gcc-aarch64-linux-gnu \
#                   libc6-dev-arm64-cross qemu-user-static
# Run the result here:  qemu-aarch64-static -L / <binary> --version
#
# `-L /`, not `-L /usr/aarch64-linux-gnu`: libstd-rust-web-dev:arm64 pulls in Debian's arm64
# libc (libc6:arm64, /lib/aarch64-linux-gnu), and with `-L /usr/aarch64-linux-gnu` qemu takes
# the cross package's loader (libc6-arm64-cross, another glibc build) but finds libc.so.6 in
# /lib/aarch64-linux-gnu through the host's ld.so.cache. The two disagree on glibc's private
# loader data, and the first pthread_create walks a corrupt stack-cache list forever: a
# process that starts threads hangs right after installing its SIGSETXID (33) handler, while
# `--version` and `log-summary`, which start none, run. `-L /` loads the matching pair.
set -euo pipefail
cd "$(dirname "$0")/.."
PROFILE=onboard
while [ $# -gt 0 ]; do
  case "$1" in
    --profile) PROFILE=${2:?--profile needs onboard or release}; shift 2 ;;
    -h|--help) sed -n '2,9p' "$0"; exit 0 ;;
    *) echo "cross-aarch64.sh: unknown option $1" >&2; exit 1 ;;
  esac
done
case "$PROFILE" in onboard|release) ;; *) echo "cross-aarch64.sh: --profile takes onboard or release" >&2; exit 1 ;; esac
TARGET=aarch64-unknown-linux-gnu
# Debian's rustc-web carries the arm64 standard library (libstd-rust-web-dev:arm64); the
# rustup toolchain on PATH does not, so name Debian's compiler and cargo explicitly.
RUSTC_BIN=${RUSTC_CROSS:-/usr/bin/rustc}
CARGO_BIN=${CARGO_CROSS:-/usr/bin/cargo}
for t in "$RUSTC_BIN" "$CARGO_BIN" aarch64-linux-gnu-gcc; do
  command -v "$t" >/dev/null || { echo "cross-aarch64.sh: $t missing (see the setup above)" >&2; exit 1; }
done
export RUSTC="$RUSTC_BIN"
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc
# zstd-sys compiles C.
export CC_aarch64_unknown_linux_gnu=aarch64-linux-gnu-gcc
export AR_aarch64_unknown_linux_gnu=aarch64-linux-gnu-ar
export CARGO_TARGET_DIR=target/cross
"$CARGO_BIN" build --profile "$PROFILE" --locked --target "$TARGET" -p flight --bin flight
out="$CARGO_TARGET_DIR/$TARGET/$PROFILE/flight"
# The onboard profile strips already; release does not.
[ "$PROFILE" = onboard ] || aarch64-linux-gnu-strip "$out"
file "$out" 2>/dev/null || true
ls -l "$out" | awk '{printf "%s: %.2f MB (%d bytes) stripped\n", $9, $5 / 1e6, $5}'
