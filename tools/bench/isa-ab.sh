#!/usr/bin/env bash
# Wall-time A/B of two instruction sets in the same minute (docs/perf.md): runs
# `mesopic bench --json --threads T --frames 200 --size SIZE --isa A` then `--isa B`, ROUNDS
# times, and prints per run the median/least ms of the total, the stages, the fused pass's
# parts and the model stages (count rows + render rows + analysis).
# Env: MESOPIC (binary, default target/release/mesopic), ROUNDS (4), T (threads, 2),
# SIZE (1320x736), ISAS ("avx2 avx512").
set -euo pipefail
BIN=${MESOPIC:-target/release/mesopic}; R=${ROUNDS:-4}; T=${T:-2}; SIZE=${SIZE:-1320x736}
ISAS=${ISAS:-avx2 avx512}
j() { python3 -c '
import json,sys
v=json.load(sys.stdin); s=v["stages"]; p=v.get("fused_parts") or {}
f=lambda d,k: "%.2f/%.2f"%(d[k]["median_ms"],d[k]["min_ms"])
print("%-7s t=%d total %s | dem %s fused %s anal %s | merge %s count %s render %s | model %.2f/%.2f" % (v["isa"], v["threads"], f(v,"total"), f(s,"demosaic"), f(s,"fused"), f(s,"analysis"), f(p,"merge_rows"), f(p,"count_rows"), f(p,"render_rows"),
  p["count_rows"]["median_ms"]+p["render_rows"]["median_ms"]+s["analysis"]["median_ms"], p["count_rows"]["min_ms"]+p["render_rows"]["min_ms"]+s["analysis"]["min_ms"]))'; }
for i in $(seq $R); do uptime | sed 's/.*load/load/'; for isa in $ISAS; do $BIN bench --json --threads $T --frames 200 --size $SIZE --isa $isa | j; done; done
