#!/usr/bin/env bash
# Bounded-memory ingest run and throughput benchmark (issue 4).
#
# Generates two epochs (the second shifted by 1 m) of N points each as binary PLY and as COLMAP
# binary models (with 1000 cameras), then ingests each pair into a tile store under
# /usr/bin/time -v with a memory budget several times smaller than the input, and prints the
# ingest report, peak RSS and throughput. By default it runs the release build of
# examples/ingest.rs (the library's ingest with the system allocator); set
# CITYDIFF_BIN=target/release/citydiff to time the command line (mimalloc, see src/main.rs).
#
#   tools/ingest_bench.sh                       # 30M points per epoch, 256 MiB, in /tmp
#   N=10000000 BUDGET=128MiB DIR=/dev/shm/cdb tools/ingest_bench.sh ply
#
# Needs about 14 GB free in DIR for the defaults (inputs, spill files and stores).
set -euo pipefail
cd "$(dirname "$0")/.."
N=${N:-30000000}
BUDGET=${BUDGET:-256MiB}
DIR=${DIR:-/tmp/citydiff-ingest-bench}
KINDS=${*:-ply colmap}
cargo build --release --example ingest >&2
TARGET=$(cargo metadata --no-deps --format-version 1 | sed -n 's/.*"target_directory":"\([^"]*\)".*/\1/p')
GEN="$TARGET/release/examples/ingest"
mkdir -p "$DIR"
for kind in $KINDS; do
  ext=$([ "$kind" = ply ] && echo .ply || echo "")
  before="$DIR/before-$N$ext" after="$DIR/after-$N$ext" store="$DIR/$kind-$N.store"
  [ -e "$before" ] || "$GEN" gen "$kind" "$before" "$N" 1 0
  [ -e "$after" ] || "$GEN" gen "$kind" "$after" "$N" 2 1.0
  rm -rf "$store"
  sync
  echo "== $kind: 2 x $N points, budget $BUDGET, $(nproc) cores, load $(cut -d' ' -f1-3 /proc/loadavg)"
  if [ -n "${CITYDIFF_BIN:-}" ]; then
    cmd=("$CITYDIFF_BIN" ingest --before "$before" --after "$after" --store "$store" --memory-budget "$BUDGET")
  else
    cmd=("$GEN" run "$before" "$after" "$store" --budget "$BUDGET")
  fi
  /usr/bin/time -v "${cmd[@]}" 2> "$DIR/$kind.time"
  grep -E "Maximum resident set size|Elapsed \(wall|User time|System time|Percent of CPU" "$DIR/$kind.time"
  rss_kb=$(sed -n 's/.*Maximum resident set size (kbytes): //p' "$DIR/$kind.time")
  echo "peak RSS $((rss_kb / 1024)) MiB against a budget of $BUDGET"
  rm -rf "$store"
done
