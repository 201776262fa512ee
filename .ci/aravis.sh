#!/usr/bin/env bash
# The Aravis GigE Vision backend, tested for real: installs libaravis and Aravis' fake GigE Vision
# camera if missing, then lints and tests mesopic-platform with its `aravis` feature. The tests
# (platform/tests/aravis_fake.rs) start `arv-fake-gv-camera-0.8 -i 127.0.0.1` themselves and
# only ever talk to loopback addresses.
#
# x86_64 only, never under qemu-user: the cross build would need the arm64 libaravis and its
# whole glib/gio stack through multiarch apt, and the fake camera is a native binary whose GVSP
# timing the tests depend on; emulating the test binary would make the timeouts measure qemu.
# Called by .ci/run after the default workspace tests.
set -euo pipefail
cd "$(dirname "$0")/.."

if [ "$(uname -m)" != x86_64 ]; then
  echo "aravis: skipped on $(uname -m) (x86_64 only, see the header of this script)"
  exit 0
fi

need=()
command -v pkg-config >/dev/null || need+=(pkg-config)
pkg-config --exists aravis-0.8 2>/dev/null || need+=(libaravis-dev)
# libaravis' pkg-config file requires libusb-1.0's.
pkg-config --exists libusb-1.0 2>/dev/null || need+=(libusb-1.0-0-dev)
command -v arv-fake-gv-camera-0.8 >/dev/null || need+=(aravis-tools)
if [ ${#need[@]} -gt 0 ]; then
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null
fi

echo "aravis: libaravis $(pkg-config --modversion aravis-0.8)"
cargo clippy -p mesopic-platform --no-deps --features aravis --all-targets --locked -- -D warnings
# The `aravis:` arm of `mesopic run`'s source opening (tools/src/cmd/run.rs).
cargo clippy -p mesopic-tools --no-deps --features aravis --bins --locked -- -D warnings
cargo test -p mesopic-platform --features aravis --locked
# `mesopic run` through a camera that is killed and restarted mid-stream (issue 8: device lost, reconnect).
cargo test -p mesopic-tools --features aravis --locked --test cli_aravis
