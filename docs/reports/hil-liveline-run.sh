#!/bin/sh
# HIL lockstep on freshly generated liveline episodes (scenes = seeds given, 50 episodes each) and the
# same episodes in the plain simulator, alone and with the safety layer. P: the policy (default: the shipped liveline one); OUT: where;
# HZ: the HIL cycle rate (default: hotstick hil's); FAMILY: the scenes' family (default liveline: docs/reports/scene-FAMILY-N.json).
#   P=policies/per-ddpg-liveline.onnx OUT=runs/hil200 HZ=100 sh docs/reports/hil-liveline-run.sh 501 502 503 504
cd "$(dirname "$0")/../.."
P=${P:-policies/per-ddpg-liveline.onnx}
OUT=${OUT:-runs/hil200}
HZARG=${HZ:+--cycle-hz $HZ}
F=${FAMILY:-liveline}
mkdir -p "$OUT"
for s in "$@"; do
  .venv/bin/hotstick hil --policy "$P" --scenario docs/reports/scene-$F-$s.json --all-episodes --duration-s 10 $HZARG --out "$OUT/hil-s$s" > "$OUT/hil-s$s.log" 2>&1
  .venv/bin/hotstick eval --policy "$P" --scenarios docs/reports/scene-$F-$s.json --episodes 50 --seed 7 --json "$OUT/sim-s$s.json" --quiet > "$OUT/sim-s$s.log" 2>&1
  # The same episodes with the safety layer in the simulator: what the harness adds beyond the layer
  # (CAN, the drives, the cycle rate) is the difference between this and the HIL run.
  .venv/bin/hotstick eval --policy "$P" --scenarios docs/reports/scene-$F-$s.json --episodes 50 --seed 7 --safety on --json "$OUT/simlayer-s$s.json" --quiet > "$OUT/simlayer-s$s.log" 2>&1
done
