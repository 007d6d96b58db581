#!/bin/bash
# The SFL MiniGrid table of docs/results.md: FourRoom (240K env steps) and MultiRoom-2/3/4
# (120K env steps, the presets' budgets since dc99cf6, 2026-12-18), seeds 0..4 each. Two lanes run side by side, one per
# core of the 2-core dev box (every run uses one torch thread): lane A takes seeds 0 2 4 and
# lane B seeds 1 3 of each layout, in the order below. Each run's training time therefore
# includes sharing the CPU with the other lane. Finished runs are skipped, so rerunning
# resumes. The last call writes the table row.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-runs/bench_v4}
mkdir -p "$OUT"
lane() {
  for L in fourroom multiroom-3 multiroom-2 multiroom-4; do
    python benchmarks/sfl_minigrid.py --layouts "$L" --seeds "$@" --out "$OUT"
  done
}
lane 0 2 4 &
a=$!
lane 1 3
wait "$a"  # a failed lane A fails the script (a bare wait would ignore it)
python benchmarks/sfl_minigrid.py --layouts fourroom multiroom-2 multiroom-3 multiroom-4 --seeds 0 1 2 3 4 \
  --out "$OUT" --write --command "bash benchmarks/run_sfl_minigrid_table.sh"
