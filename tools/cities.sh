#!/usr/bin/env bash
# The eight synthetic cities the notes score every accuracy change on (issue 6, item 12):
# business and residential, seeds 1 to 4, default size and drift, each through
# `citydiff detect` + `citydiff eval`. Prints one markdown row per city and the mean mIoU.
#
#   tools/cities.sh [CONFIG.toml ...]     # each config layered over the defaults; default: none
#
# With no config the runs use the fast registration (`[register] optimizer = "fast"`, as the
# notes' tables do); a config given replaces that, so put the optimizer in it. Cities are made
# once under $DIR/cities and reused; runs go to $DIR/<config name>/<city>. About 4 s per city
# on 2 cores once the cities exist (the eight in about 35 s).
set -euo pipefail
cd "$(dirname "$0")/.."
DIR=${DIR:-target/cities}
cargo build --release -q
BIN=$(pwd)/target/release/citydiff
mkdir -p "$DIR/cities"
configs=("$@")
if [ ${#configs[@]} -eq 0 ]; then
  printf '[register]\noptimizer = "fast"\n' > "$DIR/fast.toml"
  configs=("$DIR/fast.toml")
fi

# The number in the line of `eval`'s text report that starts with $2 (field $3, from the end).
field() { grep -m1 "^ *$2" "$1" | awk -v n="$3" '{print $(NF - n)}'; }

echo "| config | city | mIoU | F1 disappeared | F1 appeared | objects | cranes | buildings |"
echo "|---|---|---|---|---|---|---|---|"
for cfg in "${configs[@]}"; do
  name=$(basename "$cfg" .toml)
  sum=0
  for style in business residential; do
    for seed in 1 2 3 4; do
      tag=${style:0:1}$seed
      city=$DIR/cities/$tag
      [ -e "$city/synth.json" ] || "$BIN" synth --out "$city" --seed "$seed" --style "$style" > /dev/null
      run=$DIR/$name/$tag
      rm -rf "$run"
      mkdir -p "$(dirname "$run")"
      "$BIN" --config "$cfg" detect --before "$city/before" --after "$city/after" --out "$run" > /dev/null
      "$BIN" eval --truth "$city" --result "$run" > "$run.eval.txt" 2>&1
      e=$run.eval.txt
      miou=$(field "$e" "mIoU over both epochs" 0)
      objects="$(field "$e" "all " 2)/$(field "$e" "all " 3)"
      cranes="$(field "$e" "crane " 2)/$(field "$e" "crane " 3)"
      buildings="$(field "$e" "building " 2)/$(field "$e" "building " 3)"
      echo "| $name | $tag | $miou | $(field "$e" "F1 disappeared / appeared" 1) | $(field "$e" "F1 disappeared / appeared" 0) | $objects | $cranes | $buildings |"
      sum=$(awk -v a="$sum" -v b="$miou" 'BEGIN {print a + b}')
    done
  done
  echo "| $name | mean | $(awk -v s="$sum" 'BEGIN {printf "%.4f", s / 8}') | | | | | |"
done
