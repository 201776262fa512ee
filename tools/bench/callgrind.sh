#!/usr/bin/env bash
# Machine-independent cost of the per-frame path: instructions per pixel per stage, counted
# by valgrind's callgrind on a release `mesopic bench` (issue 7: under qemu time is
# meaningless, instruction counts are not).
#
# Method: two runs of the same bench, F1 and F2 timed frames after the same warm-up, one
# thread (no pool: every stage runs on the main thread, and callgrind serialises threads
# anyway). For each stage function, the inclusive instruction count of the second run minus
# the first, divided by (F2 - F1) frames and W*H pixels, is the steady-state cost of one
# frame: the one-off costs (filming the scene, building the pipeline, the warm-up, the
# window filling) cancel. Stages, from the inclusive counts of:
#   demosaic    Pipeline::push_exposure (Demosaicer::process + the window's swap)
#   merge_lmsr  HdrMerger::run (under merge_lmsr_without_y, the pipeline's since the Y
#               plane went)
#   render      Renderer::render or render_with (both renderings, tone mapping, kappa, RGB8)
#   stats+adapt Pipeline::render_inner minus merge_lmsr and render (the goal counter, the
#               adaptation step)
#   total       push_exposure + render_inner
# By default the bench runs fused frames (pipeline/src/fused.rs): the table then shows the
# fused pass (FusedRows::run) and its parts (MergeRows::row, CountBand::row,
# RenderRows::row), and the adaptation step + the analyses for the next frame (render_inner
# minus the pass). TWO_PASS=1 runs `mesopic bench --two-pass` and gives the stages above.
#
# Usage: tools/bench/callgrind.sh [WxH] [ISA] [EXPOSURES]   (default 320x184 auto 3)
# Env: MESOPIC (binary; default: build release into $CARGO_TARGET_DIR or target),
#      TWO_PASS=1 (the two-pass order's stages),
#      REUSE=1 (reuse the callgrind files already in OUT),
#      F1/F2 (timed frames of the two runs, default 4 and 12), WARM (warm-up, default 4),
#      OUT (folder for the callgrind files, default a temp folder).
# Prints a markdown table on stdout.
set -euo pipefail

SIZE=${1:-320x184}
ISA=${2:-auto}
EXPOSURES=${3:-3}
F1=${F1:-4}
F2=${F2:-12}
WARM=${WARM:-4}
cd "$(dirname "$0")/../.."
if [[ -z "${MESOPIC:-}" ]]; then
    cargo build --release -p mesopic-tools >&2
    MESOPIC="${CARGO_TARGET_DIR:-target}/release/mesopic"
fi
OUT=${OUT:-$(mktemp -d)}
W=${SIZE%x*}
H=${SIZE#*x}

command -v valgrind >/dev/null || { echo "callgrind.sh: valgrind is not installed" >&2; exit 2; }

run() { # frames -> callgrind file (REUSE=1 keeps an existing one)
    local f=$1 file="$OUT/callgrind.$SIZE.$ISA.${TWO_PASS:+two-pass.}$1"
    if [[ -n "${REUSE:-}" && -s "$file" ]]; then
        echo "$file"
        return
    fi
    valgrind --tool=callgrind --callgrind-out-file="$file" \
        "$MESOPIC" bench --size "$SIZE" --exposures "$EXPOSURES" --threads 1 --isa "$ISA" \
        --frames "$f" --warm-up "$WARM" ${TWO_PASS:+--two-pass} >/dev/null 2>"$file.log" \
        || { echo "callgrind.sh: valgrind run failed, see $file.log" >&2; exit 1; }
    echo "$file"
}

# Inclusive Ir of the function whose demangled name ends with $2 in callgrind file $1.
incl() {
    callgrind_annotate --inclusive=yes --threshold=100 "$1" 2>/dev/null \
        | awk -v f="$2" '
            # Lines: "  1,234,567 (12.3%)  file:function [binary]" (version-dependent columns).
            {
                line = $0
                gsub(/ \[[^]]*\]$/, "", line)
                if (line ~ (f "$")) {
                    n = $1; gsub(/,/, "", n)
                    if (n + 0 > best) best = n + 0
                }
            }
            # %.0f: the counts pass 2^31, where some awks clamp %d.
            END { printf "%.0f\n", best }'
}

A=$(run "$F1")
B=$(run "$F2")
frames=$((F2 - F1))
pixels=$((W * H))

per_px() { # Ir difference -> instructions per pixel per frame
    awk -v d="$1" -v f="$frames" -v p="$pixels" 'BEGIN { printf "%.1f", d / f / p }'
}
delta() { awk -v b="$(incl "$B" "$1")" -v a="$(incl "$A" "$1")" 'BEGIN { printf "%.0f", b - a }'; }

demosaic=$(delta "Pipeline::push_exposure")
inner=$(delta "Pipeline::render_inner")
total=$(awk -v d="$demosaic" -v i="$inner" 'BEGIN { printf "%.0f", d + i }')
if [[ -n "${TWO_PASS:-}" ]]; then
    merge=$(delta "HdrMerger::run")
    render=$(delta "Renderer::render(_with)?")
    stats=$(awk -v i="$inner" -v m="$merge" -v r="$render" 'BEGIN { printf "%.0f", i - m - r }')
    rows=("demosaic:$demosaic" "merge_lmsr:$merge" "statistics + adaptation:$stats"
        "render:$render" "total:$total")
else
    # The fused pass and its parts (one call per row each, never inlined), then the
    # adaptation step and the analyses for the next frame (the rest of render_inner).
    fused=$(delta "FusedRows::run")
    merge=$(delta "MergeRows::row")
    count=$(delta "CountBand::row")
    render=$(delta "RenderRows::row")
    rest=$(awk -v i="$inner" -v f="$fused" 'BEGIN { printf "%.0f", i - f }')
    rows=("demosaic:$demosaic" "fused pass:$fused" "- merge_lmsr rows:$merge"
        "- goal count rows:$count" "- render rows:$render"
        "adaptation + analysis:$rest" "total:$total")
fi
# The set the kernels ran under valgrind (whose CPUID hides AVX-512: `auto` is AVX2 there).
isa_used=$(valgrind --tool=none -q "$MESOPIC" bench --size 16x16 --frames 1 --warm-up 0 \
    --threads 1 --isa "$ISA" --json | sed -n 's/.*"isa":"\([^"]*\)".*/\1/p')

echo "Instructions per pixel per frame (callgrind, \`tools/bench/callgrind.sh $SIZE $ISA $EXPOSURES\`:"
echo "${SIZE}, ${EXPOSURES} exposures, 1 thread, isa ${isa_used}, $frames steady-state frames)"
echo
echo "| stage | instructions / pixel | instructions / frame |"
echo "| --- | ---: | ---: |"
for row in "${rows[@]}"; do
    name=${row%:*}
    n=${row##*:}
    printf '| %s | %s | %s |\n' "$name" "$(per_px "$n")" \
        "$(awk -v d="$n" -v f="$frames" 'BEGIN { printf "%.3g", d / f }')"
done
