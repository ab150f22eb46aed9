#!/usr/bin/env bash
# End-to-end benchmark of `citydiff detect` (issue 7, item 11), with the peer a user would reach
# for in the same run: CloudCompare's command-line C2C distance, both ways, on the same clouds.
#
#   tools/detect_bench.sh                       # 0.3 km2 business district, >= 3M points per epoch
#   AREA=3 DENSITY=1 tools/detect_bench.sh      # another size
#
# Environment: AREA (km2, default 0.3), DENSITY (synth feature density factor, default 10: about
# 3.2M points per epoch at 0.3 km2), SEED (1), OPTIMIZER (fast; pointnet is the paper's and
# takes about half a minute per tile), THREADS (0 = all cores), BUDGET (memory budget, default 1GiB),
# OUT (target/bench-detect), SKIP_CC=1 skips CloudCompare, KEEP_CITY=1 reuses OUT/city.
# CloudCompare comes from Debian's `cloudcompare` package (installed here when missing and
# apt-get can); it runs headless with QT_QPA_PLATFORM=offscreen.
#
# Prints one table: wall time and peak RSS of detect (GNU time), per-stage times (report.json),
# the CloudCompare times and the ratio, and the eval scores of the same run.
set -euo pipefail
cd "$(dirname "$0")/.."

AREA=${AREA:-0.3}
DENSITY=${DENSITY:-10}
SEED=${SEED:-1}
OPTIMIZER=${OPTIMIZER:-fast}
THREADS=${THREADS:-0}
BUDGET=${BUDGET:-1GiB}
OUT=${OUT:-target/bench-detect}
bin=target/release/citydiff

cargo build --release --quiet
mkdir -p "$OUT"
city=$OUT/city
if [ "${KEEP_CITY:-0}" != 1 ] || [ ! -f "$city/synth.json" ]; then
  rm -rf "$city"
  echo "bench: synth ${AREA} km2, density ${DENSITY}, seed ${SEED}"
  "$bin" synth --out "$city" --area-km2 "$AREA" --density "$DENSITY" --seed "$SEED" | tail -1
fi

cfg=$OUT/bench.toml
printf '[register]\noptimizer = "%s"\n' "$OPTIMIZER" > "$cfg"
run=$OUT/run
rm -rf "$run"
echo "bench: detect (optimizer $OPTIMIZER, threads $THREADS, budget $BUDGET)"
/usr/bin/time -f "%e %M" -o "$OUT/detect.time" \
  "$bin" --config "$cfg" detect --before "$city/before" --after "$city/after" --out "$run" \
  --threads "$THREADS" --memory-budget "$BUDGET" > "$OUT/detect.log"
read -r detect_s detect_kb < "$OUT/detect.time"
"$bin" eval --truth "$city" --result "$run" > "$OUT/eval.txt"

cc_s=""
if [ "${SKIP_CC:-0}" != 1 ]; then
  if ! command -v CloudCompare >/dev/null 2>&1 && ! command -v cloudcompare >/dev/null 2>&1; then
    if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
      DEBIAN_FRONTEND=noninteractive apt-get install -y -q cloudcompare >/dev/null || true
    fi
  fi
  cc=$(command -v CloudCompare || command -v cloudcompare || true)
  if [ -n "$cc" ]; then
    "$bin" convert "$city/before" "$OUT/before.ply" --force > /dev/null
    "$bin" convert "$city/after" "$OUT/after.ply" --force > /dev/null
    export QT_QPA_PLATFORM=offscreen
    start=$(date +%s.%N)
    # First cloud compared, second the reference; both ways, as detect compares both ways.
    "$cc" -SILENT -NO_TIMESTAMP -AUTO_SAVE OFF -O "$OUT/after.ply" -O "$OUT/before.ply" -C2C_DIST > "$OUT/cc1.log" 2>&1
    "$cc" -SILENT -NO_TIMESTAMP -AUTO_SAVE OFF -O "$OUT/before.ply" -O "$OUT/after.ply" -C2C_DIST > "$OUT/cc2.log" 2>&1
    end=$(date +%s.%N)
    cc_s=$(python3 -c "print(f'{$end - $start:.1f}')")
  else
    echo "bench: CloudCompare not available; skipping the peer"
  fi
fi

python3 - "$run/report.json" "$OUT/eval.txt" "$detect_s" "$detect_kb" "$cc_s" "$city/synth.json" <<'EOF'
import json, sys
rep = json.load(open(sys.argv[1]))
ev = open(sys.argv[2]).read().splitlines()
detect_s, detect_kb, cc_s = float(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
synth = json.load(open(sys.argv[6]))
pts = dict((e, n) for e, n in rep["input_points"])
print(f"points per epoch: before {pts.get('before')}, after {pts.get('after')}; tiles {rep['summary']['tiles']}")
print(f"detect: {detect_s:.1f} s wall, peak RSS {detect_kb/1024:.0f} MiB")
for k, v in rep["timings"]:
    print(f"  {k:<9} {v:7.1f} s")
if cc_s:
    cc = float(cc_s)
    print(f"CloudCompare C2C both ways: {cc:.1f} s; detect / CloudCompare = {detect_s/cc:.2f}")
for line in ev:
    if any(t in line for t in ("mIoU over", "F1 change", "precision", "recall", "  all ", "registered ", "before registration")):
        print("  " + line.strip())
EOF
