#!/bin/bash
# The SFL MiniGrid table of docs/results.md: FourRoom and MultiRoom-2/3/4, seeds 0..4 each,
# at the presets' 120K env steps. Two lanes run side by side (one per core of the 2-core dev
# box; every run uses one torch thread), so each run's training time includes sharing the CPU
# with the other lane. Finished runs are skipped, so rerunning resumes. The last call writes
# the table row.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-runs/bench_v2}
mkdir -p "$OUT"
for L in fourroom multiroom-3 multiroom-2 multiroom-4; do
  python benchmarks/sfl_minigrid.py --layouts "$L" --seeds 0 2 4 --out "$OUT" &
  python benchmarks/sfl_minigrid.py --layouts "$L" --seeds 1 3 --out "$OUT"
  wait
done
python benchmarks/sfl_minigrid.py --layouts fourroom multiroom-2 multiroom-3 multiroom-4 --seeds 0 1 2 3 4 \
  --out "$OUT" --write --command "bash benchmarks/run_sfl_minigrid_table.sh"
