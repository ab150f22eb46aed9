#!/usr/bin/env bash
# Ablation of the change detection (issue 6, item 12) and the tau_ss sweep over image spacing
# (issue 6, "which default serves users better"), through `citydiff detect` + `citydiff eval`
# on synthetic cities. Prints markdown tables; every run's eval.json stays under $DIR.
#
#   tools/ablation.sh ablation [SEED] [STYLE]     # each step removed in turn, + the baselines
#   tools/ablation.sh spacing  [SEED] [STYLE]     # tau_ss fixed 7 vs percentile, 0.6/1.2/2.4 m
#
# Registration is the fast solver in every run (the PointNet takes ~40 s per tile); the
# "no registration" row uses optimizer = "none". About 15 s per row on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/.."
WHAT=${1:-ablation}
SEED=${2:-1}
STYLE=${3:-business}
DIR=${DIR:-target/ablation}
cargo build --release -q
BIN=target/release/citydiff
mkdir -p "$DIR"

city() { # city SPACING -> folder
  local c="$DIR/city-$STYLE-s$SEED-sp$1"
  [ -e "$c/synth.json" ] || "$BIN" synth --out "$c" --seed "$SEED" --style "$STYLE" \
    --image-spacing-m "$1" > /dev/null
  echo "$c"
}

FAST='[register]\noptimizer = "fast"\n'

row() { # row NAME CITY CONFIG_TEXT (TOML, \n escapes)
  local name=$1 c=$2 cfg="$DIR/$1.toml" out="$DIR/run-$(basename "$2")-$1"
  printf '%b' "$3" > "$cfg"
  rm -rf "$out"
  local t0=$SECONDS
  "$BIN" --config "$cfg" detect --before "$c/before" --after "$c/after" --out "$out" > /dev/null
  "$BIN" --config "$cfg" eval --truth "$c" --result "$out" > /dev/null
  summarise "$name" "$out/eval.json" $((SECONDS - t0))
}

baseline() { # baseline KIND CITY
  local out="$DIR/base-$(basename "$2")-$1"
  "$BIN" eval --truth "$2" --baseline "$1" --out "$out" > /dev/null
  summarise "baseline $1" "$out/eval.json" "-"
}

summarise() { # summarise NAME EVAL_JSON SECONDS
  python3 - "$@" <<'EOF'
import json, sys
name, path, secs = sys.argv[1:4]
d = json.load(open(path))
p = d["points"]
kinds = {k["kind"]: k for k in p["objects"]["per_kind"]}
veh = kinds.get("vehicle")
v = f'{veh["found"]}/{veh["changed"]}' if veh else "-"
o = p["objects"]["overall"]
print(f'| {name} | {p["miou"]:.3f} | {p["f1_disappeared"]:.3f} | {p["f1_appeared"]:.3f} | '
      f'{o["found"]}/{o["changed"]} | {v} | {d["image"]["scores"]["miou"]:.3f} | {secs} |')
EOF
}

header() {
  echo
  echo "$1"
  echo
  echo "| run | mIoU | F1 disappeared | F1 appeared | objects found | vehicles found | image mIoU | s |"
  echo "|---|---|---|---|---|---|---|---|"
}

case "$WHAT" in
ablation)
  c=$(city 0.6)
  header "Ablation, $STYLE seed $SEED (\`tools/ablation.sh ablation $SEED $STYLE\`)"
  row full "$c" "$FAST"
  row no-registration "$c" '[register]\noptimizer = "none"\n'
  for step in dual_threshold normal_check mean_filter isolated_removal fov_check repopulate; do
    row "no-$step" "$c" "$FAST[compare]\n$step = false\n"
  done
  row paper-tau-cd "$c" "$FAST[compare]\ntau_cd_m = 2.0\n"
  row paper-normal-angle "$c" "$FAST[compare]\nnormal_angle_deg = 40.0\n"
  row paper-normal-gate "$c" "$FAST[compare]\nnormal_gate_margin_m = inf\n"
  row paper-repopulation "$c" "$FAST[compare]\nrepopulate_gated = false\n"
  row paper-isolated-radius "$c" "$FAST[compare]\nisolated_spacing_factor = 0.0\n"
  row stable-isolated-company "$c" "$FAST[compare]\nisolated_company = \"stable\"\n"
  row no-facing-test "$c" "$FAST[compare]\nfov_max_facing_deg = 180.0\n"
  row no-free-space "$c" "$FAST[compare]\nfree_space_check = false\n"
  row free-space-low "$c" "$FAST[compare]\nfree_space_low_tau_m = 1.25\n"
  row no-vegetation-range "$c" "$FAST[compare]\nfov_vegetation_range_m = inf\n"
  row no-tall-range "$c" "$FAST[compare]\nfov_tall_range_m = 55.0\n"
  row no-crown-fill-range "$c" "$FAST[compare]\nrepopulate_crown_range_m = inf\n"
  row no-far-occlusion "$c" "$FAST[compare]\nfov_occlusion_far_reach_m = 11.0\n"
  row no-far-gap "$c" "$FAST[compare]\nfov_occlusion_far_gap_m = 0.0\n"
  row no-vegetation-threshold "$c" "$FAST[compare]\ntau_cd_vegetation_m = 0.0\n"
  row paper-fov-check "$c" "$FAST[compare]\nfov_occlusion = false\nfree_space_check = false\nfov_max_facing_deg = 180.0\n"
  row no-ground-removal "$c" "$FAST[compare]\nremove_ground = false\n"
  baseline c2c "$c"
  baseline oracle "$c"
  ;;
spacing)
  header "tau_ss over image spacing, $STYLE seed $SEED (\`tools/ablation.sh spacing $SEED $STYLE\`)"
  for sp in 0.6 1.2 2.4; do
    c=$(city "$sp")
    row "sp$sp-fixed7" "$c" "$FAST[compare]\ntau_ss_mode = \"fixed\"\ntau_ss = 7\n"
    row "sp$sp-fixed5" "$c" "$FAST[compare]\ntau_ss_mode = \"fixed\"\ntau_ss = 5\n"
    row "sp$sp-p50" "$c" "$FAST[compare]\ntau_ss_mode = \"percentile\"\ntau_ss_percentile = 50.0\n"
    row "sp$sp-p30" "$c" "$FAST[compare]\ntau_ss_mode = \"percentile\"\ntau_ss_percentile = 30.0\n"
  done
  ;;
*)
  echo "usage: tools/ablation.sh ablation|spacing [SEED] [STYLE]" >&2
  exit 2
  ;;
esac
