#!/bin/sh
# HIL lockstep on freshly generated liveline episodes (scenes = seeds given, 50 episodes each) and the
# same episodes in the plain simulator, with the shipped liveline policy.
cd /work/main
P=policies/per-ddpg-liveline.onnx
for s in "$@"; do
  .venv/bin/hotstick hil --policy $P --scenario docs/reports/liveline-s$s.json --all-episodes --duration-s 10 --out runs/hil200v2/hil-s$s > runs/hil200v2/hil-s$s.log 2>&1
  .venv/bin/hotstick eval --policy $P --scenarios docs/reports/liveline-s$s.json --episodes 50 --seed 7 --json runs/hil200v2/sim-s$s.json --quiet > runs/hil200v2/sim-s$s.log 2>&1
done
