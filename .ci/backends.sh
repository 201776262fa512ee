#!/usr/bin/env bash
# CI for the hardware backends of mesopic-platform (x86_64): installs the system packages their
# crates build against if missing, then lints and tests the platform crate and the `mesopic run`
# source arms with every backend feature in one build (one feature set, so the platform crate
# and the binary compile once for all four backends):
# - V4L2, libcamera, GPIO: no camera or gpiochip exists on CI machines; the tests run the
#   parsing on recorded buffers and the GPIO logic through the fake lines, the device glue is
#   compiled and linted;
# - Aravis (GigE Vision), tested for real: platform/tests/aravis_fake.rs and
#   tools/tests/cli_aravis.rs start Aravis' fake camera `arv-fake-gv-camera-0.8 -i 127.0.0.1`
#   themselves and only ever talk to loopback addresses. Aravis receives GVSP on a packet
#   socket, so they need root (as CI runs).
# x86_64 only, never under qemu-user: the cross build would need the arm64 libaravis,
# libcamera and their glib/gio stacks through multiarch apt, and the fake camera is a native
# binary whose GVSP timing the tests depend on (emulating the test binary would make their
# timeouts measure qemu). Called by .ci/run; runs on its own too (as root, for apt-get).
set -euo pipefail
cd "$(dirname "$0")/.."
start=$(date +%s)
step() { printf '\n== backends: %s (%ds)\n' "$*" "$(( $(date +%s) - start ))"; }

if [ "$(uname -m)" != x86_64 ]; then
  echo "backends: skipped on $(uname -m) (x86_64 only, see the header of this script)"
  exit 0
fi

step "system packages"
need=()
# bindgen (v4l2-sys-mit, libcamera-sys) needs clang and libclang; libcamera-sys needs
# libcamera's headers and pkg-config file (Debian bookworm: libcamera 0.0.3).
command -v clang >/dev/null || need+=(clang)
ls /usr/lib/llvm-*/lib/libclang.so* >/dev/null 2>&1 || need+=(libclang-dev)
command -v pkg-config >/dev/null || need+=(pkg-config)
pkg-config --exists libcamera 2>/dev/null || need+=(libcamera-dev)
pkg-config --exists aravis-0.8 2>/dev/null || need+=(libaravis-dev)
# libaravis' pkg-config file requires libusb-1.0's.
pkg-config --exists libusb-1.0 2>/dev/null || need+=(libusb-1.0-0-dev)
command -v arv-fake-gv-camera-0.8 >/dev/null || need+=(aravis-tools)
if [ ${#need[@]} -gt 0 ]; then
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
fi
echo "libcamera $(pkg-config --modversion libcamera), libaravis $(pkg-config --modversion aravis-0.8)"

features=v4l2,libcamera,gpio,aravis

step "cargo clippy -p mesopic-platform --features $features"
cargo clippy -p mesopic-platform --no-deps --features "$features" --all-targets --locked -- -D warnings

step "cargo clippy -p mesopic-tools --features $features (the run.rs source arms)"
cargo clippy -p mesopic-tools --no-deps --features "$features" --bins --locked -- -D warnings

step "cargo test -p mesopic-platform --features $features (Aravis against its fake camera)"
cargo test -p mesopic-platform --features "$features" --locked

step "mesopic run through a fake camera killed and restarted mid-stream (issue 8: device lost, reconnect)"
cargo test -p mesopic-tools --features "$features" --locked --test cli_aravis

step "done"
