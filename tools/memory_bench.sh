#!/usr/bin/env bash
# Peak memory of `citydiff detect` against city size (issue 7, item 2: peak RSS independent of
# the city, within 20% between a 0.3 km² and a 3 km² city, time close to linear).
#
#   tools/memory_bench.sh                        # 0.3 and 3 km², seed 2, three runs each
#   AREAS="0.3 1 3" RUNS=1 tools/memory_bench.sh
#
# Environment: AREAS (km², default "0.3 3"), SEED (2), DENSITY (synth feature density factor,
# default 1), RUNS (3), THREADS (2), BUDGET (1GiB), OPTIMIZER (fast), OUT (target/bench-memory),
# KEEP_CITY=1 reuses OUT/city-AREA, CONFIG (a config file used instead of the generated one,
# e.g. for another tiling.tile_size_m; put the optimizer in it: OPTIMIZER is then ignored).
# Each run is a fresh `detect` (no reuse of tiles) under GNU time; the peak is the process's
# maximum resident set (ru_maxrss), mapped tile pages included.
#
# Prints one row per city (points, tiles, wall times, peaks) and the ratios of the largest city
# to the smallest: peak (of the means) and time per point.
set -euo pipefail
# The config's path as given, from the caller's folder.
if [ -n "${CONFIG:-}" ]; then
  [ -f "$CONFIG" ] || { echo "memory: no config file $CONFIG" >&2; exit 2; }
  CONFIG=$(realpath -- "$CONFIG")
fi
cd "$(dirname "$0")/.."

AREAS=${AREAS:-0.3 3}
SEED=${SEED:-2}
DENSITY=${DENSITY:-1}
RUNS=${RUNS:-3}
THREADS=${THREADS:-2}
BUDGET=${BUDGET:-1GiB}
OPTIMIZER=${OPTIMIZER:-fast}
OUT=${OUT:-target/bench-memory}
target_dir=$(cargo metadata --format-version 1 --no-deps | python3 -c 'import json,sys; print(json.load(sys.stdin)["target_directory"])')
bin=$target_dir/release/citydiff

cargo build --release --quiet
mkdir -p "$OUT"
cfg=$OUT/bench.toml
if [ -n "${CONFIG:-}" ]; then
  cp -- "$CONFIG" "$cfg"
else
  printf '[register]\noptimizer = "%s"\n' "$OPTIMIZER" > "$cfg"
fi
rows=$OUT/rows.txt
: > "$rows"
for area in $AREAS; do
  city=$OUT/city-$area
  if [ "${KEEP_CITY:-0}" != 1 ] || [ ! -f "$city/synth.json" ]; then
    rm -rf "$city"
    echo "memory: synth ${area} km2, density ${DENSITY}, seed ${SEED}"
    "$bin" synth --out "$city" --area-km2 "$area" --density "$DENSITY" --seed "$SEED" | tail -1
  fi
  for run in $(seq 1 "$RUNS"); do
    res=$OUT/run-$area
    rm -rf "$res"
    /usr/bin/time -f "%e %M" -o "$OUT/time.txt" \
      "$bin" --config "$cfg" detect --before "$city/before" --after "$city/after" --out "$res" \
      --threads "$THREADS" --memory-budget "$BUDGET" > "$OUT/detect.log" 2>&1 \
      || { echo "memory: detect failed on $area km2, see $OUT/detect.log"; exit 1; }
    read -r wall_s peak_kb < "$OUT/time.txt"
    echo "memory: $area km2 run $run: $wall_s s, $((peak_kb / 1024)) MiB"
    echo "$area $wall_s $peak_kb $res" >> "$rows"
  done
done

python3 - "$rows" <<'EOF'
import json, sys
runs = {}
for line in open(sys.argv[1]):
    area, wall, kb, res = line.split()
    r = runs.setdefault(area, {"wall": [], "mib": [], "res": res})
    r["wall"].append(float(wall))
    r["mib"].append(int(kb) / 1024)
print(f"{'km2':>5} {'points':>10} {'tiles':>6} {'wall s':>18} {'peak MiB':>18}")
summary = []
for area, r in runs.items():
    rep = json.load(open(f"{r['res']}/report.json"))
    pts = sum(n for _, n in rep["input_points"])
    tiles = rep["summary"]["tiles"]
    wall = sum(r["wall"]) / len(r["wall"])
    mib = sum(r["mib"]) / len(r["mib"])
    walls = ", ".join(f"{w:.1f}" for w in r["wall"])
    mibs = ", ".join(f"{m:.0f}" for m in r["mib"])
    print(f"{area:>5} {pts:>10} {tiles:>6} {walls:>18} {mibs:>18}")
    summary.append((float(area), pts, wall, mib, min(r["mib"]), max(r["mib"])))
if len(summary) > 1:
    summary.sort()
    a, b = summary[0], summary[-1]
    print(f"peak ratio {b[0]} / {a[0]} km2: {b[3] / a[3]:.2f} (means), {b[5] / a[4]:.2f} (worst pair)")
    print(f"time per point ratio: {(b[2] / b[1]) / (a[2] / a[1]):.2f} ({b[1] / a[1]:.1f}x the points)")
EOF
