#!/usr/bin/env bash
# The paper's Fig. 8 on a synthetic city (issue 5, item 4): loss against step and against wall
# time for the PointNet and the direct optimiser (STEPS each, default 5000) and the fast solver,
# on one tile. Writes OUT/fig8_<optimizer>.csv, OUT/fig8.csv (all of them) and OUT/fig8.png.
#
#   tools/fig8.sh                  # seed 1, tile 2466,954, 5000 steps (about 10-20 min on 2 cores)
#   STEPS=1500 TILE=2467,954 tools/fig8.sh
#
# Environment: SEED (1), TILE (IX,IY of the example's 150 m tiles counted from the cities' south-west corner, default 1,1: a central
# block of the default city), STEPS (5000), BUDGET (point budget per epoch, default the config's 20000),
# OUT (target/fig8). The plot needs Python 3 with matplotlib (installed with pip --user when
# missing).
set -euo pipefail
cd "$(dirname "$0")/.."
SEED=${SEED:-1}
TILE=${TILE:-1,1}
STEPS=${STEPS:-5000}
BUDGET=${BUDGET:-20000}
OUT=${OUT:-target/fig8}
mkdir -p "$OUT"
cargo build --release --quiet --example register_synth
city=$OUT/city
if [ ! -f "$city/synth.json" ]; then
  rm -rf "$city"
  cargo run --release --quiet -- synth --out "$city" --seed "$SEED" > /dev/null
fi
for opt in fast direct pointnet; do
  echo "fig8: $opt ($STEPS steps) on tile $TILE"
  target/release/examples/register_synth "$city" "$OUT/run_$opt" --optimizer "$opt" \
    --steps "$STEPS" --budget "$BUDGET" --only "$TILE" --history "$OUT/fig8_$opt.csv" \
    | grep -E "^tile|RMS|registered" || true
done
{
  echo "optimizer,tile_x,tile_y,step,wall_s,loss"
  for opt in fast direct pointnet; do tail -n +2 "$OUT/fig8_$opt.csv" | sed "s/^/$opt,/"; done
} > "$OUT/fig8.csv"
python3 -c "import matplotlib" 2>/dev/null || python3 -m pip install --quiet --user matplotlib
python3 - "$OUT/fig8.csv" "$OUT/fig8.png" <<'PY'
import csv, sys
import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt
rows = list(csv.DictReader(open(sys.argv[1])))
fig, ax = plt.subplots(1, 2, figsize=(11, 4))
for opt, style in (("pointnet", "-"), ("direct", "--"), ("fast", "o-")):
    r = [x for x in rows if x["optimizer"] == opt]
    if not r:
        continue
    step = [int(x["step"]) for x in r]
    wall = [float(x["wall_s"]) for x in r]
    loss = [float(x["loss"]) for x in r]
    ax[0].plot(step, loss, style, label=opt, markersize=3)
    ax[1].plot(wall, loss, style, label=opt, markersize=3)
    print(f"{opt}: loss {loss[0]:.4f} -> {loss[-1]:.4f} after {step[-1]} steps, {wall[-1]:.1f} s"
          + "".join(f"; at step {s}: {loss[min(range(len(step)), key=lambda i: abs(step[i]-s))]:.4f}"
                    for s in (500, 1500, 5000) if step[-1] >= s))
for a, xl in zip(ax, ("step", "wall time, s")):
    a.set_xlabel(xl); a.set_ylabel("loss (clamped Chamfer + regulariser)"); a.grid(alpha=.3); a.legend()
ax[1].set_xscale("log")
fig.suptitle("citydiff registration loss (the paper's Fig. 8)")
fig.tight_layout()
fig.savefig(sys.argv[2], dpi=110)
print("fig8:", sys.argv[2])
PY
