#!/usr/bin/env bash
# Regenerates the automata benchmark (paper §V-A, Tables I and II) into ${1:-runs/automata}.
# Cells are cached by the hash of their resolved spec, so the stages below can be interrupted and
# resumed; the last command only assembles the tables from whatever cells exist.
set -euo pipefail
OUT=${1:-runs/automata}
# stage 1: seed 0, attention everywhere + all baselines
latmos automata run --config paper --seeds 0 --out "$OUT" --only backbone=attention --only baselines_ --no-progress
# stage 2: seed 0, GRU and SSM
latmos automata run --config paper --seeds 0 --out "$OUT" --only backbone=gru --only backbone=ssm --no-progress
# stage 3: everything for 3 seeds (what was already computed is reused)
latmos automata run --config paper --seeds 0-2 --out "$OUT" --no-progress
