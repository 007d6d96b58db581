#!/bin/bash
# The SFL MiniGrid table of docs/results.md: FourRoom 5 seeds at the preset's 120K frames,
# MultiRoom-2/3/4 1 seed at 60K frames with one SF update per 16 env steps (CPU time).
# Each run takes the shared heavy-job lock so that timings are not perturbed by other jobs;
# finished runs are skipped, so rerunning resumes. The last call writes the table row.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-runs/bench_sfl_minigrid}
LOCK=${LOCK:-/tmp/heavy.lock}
for s in 0 1 2 3 4; do
  flock "$LOCK" python benchmarks/sfl_minigrid.py --layouts fourroom --seeds "$s" --out "$OUT"
done
for L in multiroom-2 multiroom-3 multiroom-4; do
  for s in 0; do
    flock "$LOCK" python benchmarks/sfl_minigrid.py --layouts "$L" --seeds "$s" --frames 60000 \
      --set frames_per_update=16 --out "$OUT"
  done
done
python benchmarks/sfl_minigrid.py --layouts fourroom --seeds 0 1 2 3 4 --out "$OUT" --write \
  --command "bash benchmarks/run_sfl_minigrid_table.sh"
