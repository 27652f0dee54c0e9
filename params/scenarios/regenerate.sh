#!/usr/bin/env bash
# Regenerate every committed scenario in this folder. The generators are deterministic by
# seed, so this rewrites the files byte for byte (run from anywhere; PYTHON overrides the
# interpreter, default the checkout's .venv).
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=${PYTHON:-.venv/bin/python}
OUT=params/scenarios
gen() { "$PY" -m swarmdiff_planner.cli scenario generate "$@"; }

for density in sparse middle dense; do
  for n in 20 50 100 500; do
    gen --env env1 --density "$density" --robots "$n" --seed 1 -o "$OUT/env1_${density}_n${n}.yaml"
  done
done
for n in 20 50 100 500; do
  gen --env env2 --robots "$n" --seed 1 -o "$OUT/env2_n${n}.yaml"
done
gen --env scatter --robots 10 --seed 1 -o "$OUT/scatter_10.yaml"
gen --env maze --robots 10 --seed 1 -o "$OUT/maze_10.yaml"
