#!/usr/bin/env bash
# Fuzzes every citydiff parser with cargo-fuzz (issue 2, item 9), one target after another.
#
#   tools/fuzz.sh [SECONDS] [TARGET...]
#
# SECONDS per target (default 600); TARGETs default to all, in this order:
# colmap_bin colmap_txt ply pcd las xyz crs config. Needs a nightly toolchain and cargo-fuzz
# (`cargo install cargo-fuzz`). Steps: build every target (release, debug assertions, ASan),
# write each target's seeds into fuzz/corpus/<target>/ (the corpus is git-ignored and grows
# from run to run), run libFuzzer with a 2 GiB memory limit (a header that makes a reader
# allocate more is a finding) and a 10 s per-input timeout, then print executions, exec/s,
# coverage and findings per target. Logs: fuzz/artifacts/logs/<target>.log; reproducers:
# fuzz/artifacts/<target>/ (replay one with `cargo +nightly fuzz run <target> <file>`, or the
# built binary fuzz/target/<host>/release/<target> <file>).
#
# Environment: FUZZ_KEEP_GOING=1 runs libFuzzer in fork mode (-fork=1) and keeps going after
# a crash, to collect several findings in one run. Exit status: 0 if no target found
# anything, 1 otherwise.
set -uo pipefail
# The whole script is one block, so editing this file while it runs cannot derail it.
{
cd "$(dirname "$0")/.."
root=$(pwd)

secs=${1:-600}
shift || true
targets=("$@")
if [ ${#targets[@]} -eq 0 ]; then
  targets=(colmap_bin colmap_txt ply pcd las xyz crs config)
fi

host=$(rustc +nightly -vV | sed -n 's/^host: //p')
bin=$root/fuzz/target/$host/release
echo "fuzz: building ${#targets[@]} targets (cargo +nightly fuzz build)"
(cd fuzz && cargo +nightly fuzz build) || exit 2

# Removes the scratch folders (/dev/shm/citydiff-fuzz-<pid>) of fuzzer processes that ended.
clean_scratch() {
  for d in /dev/shm/citydiff-fuzz-*; do
    [ -d "$d" ] || continue
    kill -0 "${d##*-}" 2>/dev/null || rm -rf "$d"
  done
}

mkdir -p fuzz/artifacts/logs
for t in "${targets[@]}"; do
  CITYDIFF_FUZZ_SEEDS=$root/fuzz/corpus/$t "$bin/$t" -runs=0 2>&1 | tail -n 1
done
clean_scratch

# Longest input libFuzzer makes: room for many records where the format needs it.
max_len() {
  case $1 in
    colmap_bin | colmap_txt | las) echo 16384 ;;
    *) echo 4096 ;;
  esac
}

rows=()
found_any=0
for t in "${targets[@]}"; do
  mkdir -p "fuzz/artifacts/$t"
  log=$root/fuzz/artifacts/logs/$t.log
  marker=$(mktemp)
  args=(-max_total_time="$secs" -rss_limit_mb=2048 -malloc_limit_mb=2048 -timeout=10
    -max_len="$(max_len "$t")" -print_final_stats=1)
  [ -f "fuzz/dicts/$t.dict" ] && args+=(-dict="$root/fuzz/dicts/$t.dict")
  if [ "${FUZZ_KEEP_GOING:-0}" = 1 ]; then
    args+=(-fork=1 -ignore_crashes=1 -ignore_ooms=1 -ignore_timeouts=1)
  fi
  echo "fuzz: $t for ${secs}s (log $log)"
  start=$(date +%s)
  # The binaries built above are run directly (as `cargo fuzz run` would), so every target
  # tests the same build even while the crate's sources change.
  (cd fuzz && exec "$bin/$t" -artifact_prefix="$root/fuzz/artifacts/$t/" "${args[@]}" \
    "$root/fuzz/corpus/$t") >"$log" 2>&1
  rc=$?
  clean_scratch
  took=$(($(date +%s) - start))
  # Final stats when libFuzzer printed them, else the last status line.
  execs=$(sed -n 's/^stat::number_of_executed_units: *//p' "$log" | tail -n 1)
  [ -n "$execs" ] || execs=$(grep -oE '^#[0-9]+' "$log" | tail -n 1 | tr -d '#')
  rate=$(sed -n 's/^stat::average_exec_per_sec: *//p' "$log" | tail -n 1)
  [ -n "$rate" ] || rate=$((${execs:-0} / (took > 0 ? took : 1)))
  cov=$(grep -oE 'cov: [0-9]+' "$log" | tail -n 1 | cut -d' ' -f2)
  corpus=$(find "fuzz/corpus/$t" -type f | wc -l)
  new=$(find "fuzz/artifacts/$t" -type f -newer "$marker" | sort)
  rm -f "$marker"
  n=0
  [ -n "$new" ] && n=$(echo "$new" | wc -l)
  if [ "$n" -gt 0 ] || { [ "$rc" -ne 0 ] && [ "${FUZZ_KEEP_GOING:-0}" != 1 ]; }; then
    found_any=1
    [ "$n" -gt 0 ] || n="rc $rc"
  fi
  rows+=("$(printf '%-11s %12s %9s %7s %7s %9s' "$t" "${execs:-?}" "${rate:-?}" "${cov:-?}" "$corpus" "$n")")
  if [ -n "$new" ]; then
    echo "$new" | sed 's/^/  finding: /'
    grep -m 3 -E 'panicked at|ERROR: AddressSanitizer|ERROR: libFuzzer|out-of-memory|malloc\(' "$log" | sed 's/^/  /'
  fi
done

echo
echo "fuzz: $(date -u +%Y-%m-%d), ${secs}s per target"
printf '%-11s %12s %9s %7s %7s %9s\n' target executions exec/s cov corpus findings
printf '%s\n' "${rows[@]}"
exit $found_any
}
