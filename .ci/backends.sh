#!/usr/bin/env bash
# CI for the V4L2, libcamera and GPIO backends of mesopic-platform (x86_64): installs the system
# packages their crates build against if missing, then lints and tests the platform crate with
# the three features. No camera or gpiochip exists on CI machines: the tests run the parsing on
# recorded buffers and the GPIO logic through the fake lines; the device glue is compiled and
# linted. Called by .ci/run; runs on its own too (as root, for apt-get).
set -euo pipefail
cd "$(dirname "$0")/.."
start=$(date +%s)
step() { printf '\n== backends: %s (%ds)\n' "$*" "$(( $(date +%s) - start ))"; }

step "system packages"
need=()
# bindgen (v4l2-sys-mit, libcamera-sys) needs clang and libclang; libcamera-sys needs
# libcamera's headers and pkg-config file (Debian bookworm: libcamera 0.0.3).
command -v clang >/dev/null || need+=(clang)
ls /usr/lib/llvm-*/lib/libclang.so* >/dev/null 2>&1 || need+=(libclang-dev)
pkg-config --exists libcamera 2>/dev/null || need+=(libcamera-dev)
command -v pkg-config >/dev/null || need+=(pkg-config)
if [ ${#need[@]} -gt 0 ]; then
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
fi
echo "libcamera $(pkg-config --modversion libcamera)"

features=v4l2,libcamera,gpio

step "cargo clippy -p mesopic-platform --features $features"
cargo clippy -p mesopic-platform --no-deps --features "$features" --all-targets --locked -- -D warnings

step "cargo clippy -p mesopic-tools --features $features (the run.rs source arms)"
cargo clippy -p mesopic-tools --no-deps --features "$features" --bins --locked -- -D warnings

step "cargo test -p mesopic-platform --features $features"
cargo test -p mesopic-platform --features "$features" --locked

step "done"
