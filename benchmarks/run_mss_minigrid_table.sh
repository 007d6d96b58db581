#!/bin/bash
# MSS on the MiniGrid protocol at the SFL presets' budgets: 240K env steps per FourRoom run
# (minigrid-fourroom's total_frames) and 120K per MultiRoom run (minigrid-multiroom's), no time
# cap, seeds 0..4. ENVS picks the layouts (default: all four); VARIANT picks the presets
# (default: fourroom / multiroom, the MSS authors' rules; legacy: fourroom-legacy /
# multiroom-legacy, the rules of the rows measured on 2026-12-15). Two lanes (seeds 0 2 and
# 1 3 4) run side by side on the 2-core dev box (each with one torch thread, each writing its
# own JSON); the lanes' runs are then merged and the MSS rows of docs/results.md rewritten
# from every run under OUT (WRITE=0 skips that, e.g. for the legacy comparison).
# Rerunning resumes (finished runs are skipped).
set -euo pipefail
cd "$(dirname "$0")/.."
ENVS=${ENVS:-fourroom multiroom3 multiroom2 multiroom4}
VARIANT=${VARIANT:-default}
OUT=${OUT:-runs/mss_v3_$VARIANT}
WRITE=${WRITE:-1}
mkdir -p "$OUT"
steps_for() { case "$1" in fourroom) echo 240000 ;; *) echo 120000 ;; esac; }
lane() {  # lane <json> <seeds...>: every env of ENVS in order, at its budget
  local out=$1; shift
  for env in $ENVS; do
    python benchmarks/mss_minigrid.py --envs "$env" --seeds "$@" --steps "$(steps_for "$env")" \
      --time-budget 1e9 --variant "$VARIANT" --resume --out "$out"
  done
}
lane "$OUT/lane_a.json" 0 2 &
lane_a=$!
lane "$OUT/lane_b.json" 1 3 4
wait "$lane_a"  # fail here if lane A failed (a bare `wait` returns 0)
python - "$OUT" <<'PY'
import json, sys
from pathlib import Path
out = Path(sys.argv[1])
# every lane file, including extra lanes run by hand (docs/results.md: lane_c.json)
runs = [r for f in sorted(out.glob("lane_*.json")) for r in json.loads(f.read_text())]
dup = {(r["env"], r["seed"]) for r in runs if sum((q["env"], q["seed"]) == (r["env"], r["seed"]) for q in runs) > 1}
if dup:
    raise SystemExit(f"runs in more than one lane file: {sorted(dup)}; keep one of each")
(out / "all.json").write_text(json.dumps(sorted(runs, key=lambda r: (r["env"], r["seed"])), indent=1))
PY
if [ "$WRITE" = 1 ]; then
  python benchmarks/mss_minigrid.py --report-only --out "$OUT/all.json" --write-results docs/results.md \
    --command "VARIANT=$VARIANT bash benchmarks/run_mss_minigrid_table.sh"
fi
