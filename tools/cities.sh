#!/usr/bin/env bash
# The eight synthetic cities the notes score every accuracy change on (issue 6, item 12):
# business and residential, seeds 1 to 4, default size and drift, each through
# `citydiff detect` + `citydiff eval`. Prints one markdown row per city (with whether it meets
# every target of issue 6, item 12, and whether it does over the changes the other drive looked
# at, eval's "observable changes only") and the mean mIoU with the number of cities that do.
#
#   tools/cities.sh [CONFIG.toml ...]     # each config layered over the defaults; default: none
#   SEEDS="5 6 7" tools/cities.sh ...     # other seeds: cities no default was tuned on
#   INPUT=lidar tools/cities.sh ...       # each city's LiDAR-like copy (synth --lidar-copy): its
#                                         # points without tracks, with GPS times, and the drives'
#                                         # trajectories (free-space rays matched by GPS time)
#   INPUT=lidar-no-trajectory ...         # the same points without the trajectories (no
#                                         # field-of-view check)
#   INPUT=lidar-scan ...                  # each city scanned by a mobile LiDAR profiler on the
#                                         # same drives (synth --lidar-scan), with its own truth
#
# With no config the runs use the fast registration (`[register] optimizer = "fast"`, as the
# notes' tables do); a config given replaces that, so put the optimizer in it. Cities are made
# once under $DIR/cities and reused; runs go to $DIR/runs/<config name>/<city>. About 4 s per city
# on 2 cores once the cities exist (the eight in about 35 s).
set -euo pipefail
# Config paths as given, from the caller's folder.
configs=()
for c in "$@"; do
  [ -f "$c" ] || { echo "cities.sh: no config file $c" >&2; exit 2; }
  configs+=("$(realpath -- "$c")")
done
DIR=$(realpath -m -- "${DIR:-$(dirname "$0")/../target/cities}")
# Seeds: whole numbers separated by blanks or newlines, each once (unset: 1 to 4).
SEEDS=${SEEDS-1 2 3 4}
seeds=()
set -f # a seed is never a file pattern
for s in $SEEDS; do
  [[ $s =~ ^[0-9]+$ ]] || { echo "cities.sh: SEEDS must be whole numbers, got '$s'" >&2; exit 2; }
  s=$((10#$s))
  [[ " ${seeds[*]-} " != *" $s "* ]] || { echo "cities.sh: seed $s given twice in SEEDS" >&2; exit 2; }
  seeds+=("$s")
done
set +f
[ ${#seeds[@]} -gt 0 ] || { echo "cities.sh: SEEDS is empty" >&2; exit 2; }
INPUT=${INPUT:-colmap}
case $INPUT in
  colmap) cities=cities; runs=runs ;;
  lidar | lidar-no-trajectory) cities=cities-lidar; runs=runs-$INPUT ;;
  lidar-scan) cities=cities-lidar-scan; runs=runs-$INPUT ;;
  *) echo "cities.sh: INPUT must be colmap, lidar, lidar-no-trajectory or lidar-scan, got '$INPUT'" >&2; exit 2 ;;
esac
cd "$(dirname "$0")/.."
cargo build --release -q
BIN=${CARGO_TARGET_DIR:-$(pwd)/target}/release/citydiff
mkdir -p "$DIR/$cities"
if [ ${#configs[@]} -eq 0 ]; then
  printf '[register]\noptimizer = "fast"\n' > "$DIR/fast.toml"
  configs=("$DIR/fast.toml")
fi

# Field $3 (counted from the end) of the first line of `eval`'s text report $1 that starts
# with $2; a missing line stops the script with the report shown.
field() {
  local line
  line=$(grep -m1 "^ *$2" "$1") || { cat "$1" >&2; echo "cities.sh: no '$2' in $1" >&2; exit 1; }
  awk -v n="$3" '{print $(NF - n)}' <<< "$line"
}

# Issue 6's targets for one city: mIoU 0.85, both F1s 0.8, every changed crane and building
# found, 80% of the changed vehicles (both columns use them).
T_MIOU=0.85
T_F1=0.8
T_VEHICLES=0.8

echo "| config | city | mIoU | F1 disappeared | F1 appeared | objects | cranes | buildings | vehicles | #6 targets | observable |"
echo "|---|---|---|---|---|---|---|---|---|---|---|"
for cfg in "${configs[@]}"; do
  name=$(basename "$cfg" .toml)
  sum=0
  met=0
  obs_met=0
  for style in business residential; do
    for seed in "${seeds[@]}"; do
      tag=${style:0:1}$seed
      city=$DIR/$cities/$tag
      truth=$city
      if [ "$INPUT" = colmap ]; then
        [ -e "$city/synth.json" ] || "$BIN" synth --out "$city" --seed "$seed" --style "$style" > /dev/null
        inputs=(--before "$city/before" --after "$city/after")
      elif [ "$INPUT" = lidar-scan ]; then
        [ -e "$city/synth.json" ] || "$BIN" synth --out "$city" --seed "$seed" --style "$style" --lidar-scan > /dev/null
        truth=$city/lidar_scan
        inputs=(--before "$truth/before.ply" --after "$truth/after.ply" --before-trajectory "$truth/before_trajectory.csv" --after-trajectory "$truth/after_trajectory.csv")
      else
        [ -e "$city/synth.json" ] || "$BIN" synth --out "$city" --seed "$seed" --style "$style" --lidar-copy > /dev/null
        inputs=(--before "$city/lidar/before.ply" --after "$city/lidar/after.ply")
        [ "$INPUT" = lidar-no-trajectory ] || inputs+=(--before-trajectory "$city/lidar/before_trajectory.csv" --after-trajectory "$city/lidar/after_trajectory.csv")
      fi
      run=$DIR/$runs/$name/$tag
      rm -rf "$run"
      mkdir -p "$(dirname "$run")"
      "$BIN" --config "$cfg" detect "${inputs[@]}" --out "$run" \
        > "$run.detect.txt" 2>&1 || { cat "$run.detect.txt" >&2; exit 1; }
      "$BIN" eval --truth "$truth" --result "$run" > "$run.eval.txt" 2>&1 \
        || { cat "$run.eval.txt" >&2; exit 1; }
      e=$run.eval.txt
      # One field per assignment, so that a missing one stops the script (set -e).
      miou=$(field "$e" "mIoU over both epochs" 0)
      f1_d=$(field "$e" "F1 disappeared / appeared" 1)
      f1_a=$(field "$e" "F1 disappeared / appeared" 0)
      [[ $miou =~ ^[0-9.]+$ ]] || { echo "cities.sh: no mIoU in $e" >&2; exit 1; }
      row="| $name | $tag | $miou | $f1_d | $f1_a"
      meets=yes
      awk -v m="$miou" -v d="$f1_d" -v a="$f1_a" -v tm="$T_MIOU" -v tf="$T_F1" \
        'BEGIN {exit !(m >= tm && d >= tf && a >= tf)}' || meets=no
      for kind in "all " "crane " "building " "vehicle "; do
        found=$(field "$e" "$kind" 2)
        changed=$(field "$e" "$kind" 3)
        cell="$found/$changed"
        case $kind in
          "crane " | "building ") [ "$found" = "$changed" ] || meets=no ;;
          "vehicle ")
            cell="$cell ($(awk -v f="$found" -v c="$changed" 'BEGIN {printf "%.0f%%", c ? 100 * f / c : 100}'))"
            awk -v f="$found" -v c="$changed" -v tv="$T_VEHICLES" 'BEGIN {exit !(f >= tv * c)}' || meets=no
            ;;
        esac
        row="$row | $cell"
      done
      # The same targets over the changes the other drive looked at (eval's "observable
      # changes only": no two-drive method can find the rest); "-" where the truth does not say.
      obs=-
      if grep -q '^observable changes only' "$e"; then
        obs=$(sed -n '/^observable changes only/,/objects found/p' "$e" | tr '(),/' '    ' |
          awk -v tm="$T_MIOU" -v tf="$T_F1" -v tv="$T_VEHICLES" '
          /mIoU/ { for (i = 1; i < NF; i++) { if ($i == "mIoU") m = $(i + 1); if ($i == "disappeared") d = $(i + 1); if ($i == "appeared") a = $(i + 1) } }
          /objects found/ { for (i = 1; i < NF; i++) { if ($i == "building" || $i == "crane") { if ($(i + 1) != $(i + 2)) bad = 1 } if ($i == "vehicle" && $(i + 1) < tv * $(i + 2)) bad = 1 } }
          END { print (m >= tm && d >= tf && a >= tf && !bad) ? "yes" : "no" }')
      fi
      echo "$row | $meets | $obs |"
      [ "$meets" = no ] || met=$((met + 1))
      [ "$obs" != yes ] || obs_met=$((obs_met + 1))
      sum=$(awk -v a="$sum" -v b="$miou" 'BEGIN {print a + b}')
    done
  done
  echo "| $name | mean | $(awk -v s="$sum" -v n=$((2 * ${#seeds[@]})) 'BEGIN {printf "%.4f", s / n}') | | | | | | | $met of $((2 * ${#seeds[@]})) | $obs_met |"
done
