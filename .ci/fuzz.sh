#!/usr/bin/env bash
# Fuzz smoke run: every cargo-fuzz target of fuzz/ for a few seconds, starting from its corpus in
# fuzz/corpus/<target>/ (nothing new is written to the corpus). Installs the nightly toolchain
# and cargo-fuzz when they are missing. A crash or a leak fails the run and leaves the input in
# fuzz/artifacts/<target>/. Long runs (issue 8: at least 10 minutes a target):
#   cd fuzz && cargo +nightly fuzz run <target> corpus/<target> -- -max_total_time=600
# Usage: .ci/fuzz.sh [SECONDS_PER_TARGET]   (default 20)
set -euo pipefail
cd "$(dirname "$0")/../fuzz"
secs="${1:-20}"

rustup toolchain list | grep -q '^nightly' || rustup toolchain install nightly --profile minimal
command -v cargo-fuzz >/dev/null || cargo install --locked cargo-fuzz

# The fuzz crate stands alone (its own Cargo.lock, not a workspace member); its build goes to
# target/ under fuzz/ unless CARGO_TARGET_DIR says otherwise.
cargo +nightly fuzz build -O
for target in $(cargo +nightly fuzz list); do
  corpus="corpus/$target"
  mkdir -p "$corpus"
  # A scratch copy of the corpus: libFuzzer adds what it finds to its first corpus folder.
  scratch="$(mktemp -d)"
  cp -r "$corpus/." "$scratch/"
  printf '\n== fuzz %s: %ss on %s inputs\n' "$target" "$secs" "$(ls "$corpus" | wc -l)"
  cargo +nightly fuzz run -O "$target" "$scratch" -- \
    -max_total_time="$secs" -rss_limit_mb=2048 -timeout=10 -print_final_stats=1
  rm -rf "$scratch"
done
