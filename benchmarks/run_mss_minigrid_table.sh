#!/bin/bash
# MSS on the MiniGrid protocol: 120K env steps per FourRoom run and 60K per MultiRoom run
# (the SFL presets' total_frames when the MSS rows were measured; the SFL presets have trained
# twice as long since dc99cf6, 2026-12-18), no time cap, seeds 0..4. ENVS picks
# the layouts (default: all four). Two lanes (seeds 0 2 and 1 3 4) run side by side on the
# 2-core dev box (each with one torch thread, each writing its own JSON); the lanes' runs are
# then merged and the MSS rows of docs/results.md rewritten from every run under OUT.
# Rerunning resumes (finished runs are skipped).
set -euo pipefail
cd "$(dirname "$0")/.."
ENVS=${ENVS:-fourroom multiroom3 multiroom2 multiroom4}
OUT=${OUT:-runs/mss_v2}
mkdir -p "$OUT"
steps_for() { case "$1" in fourroom) echo 120000 ;; *) echo 60000 ;; esac; }
lane() {  # lane <json> <seeds...>: every env of ENVS in order, at its budget
  local out=$1; shift
  for env in $ENVS; do
    python benchmarks/mss_minigrid.py --envs "$env" --seeds "$@" --steps "$(steps_for "$env")" \
      --time-budget 1e9 --resume --out "$out"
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
python benchmarks/mss_minigrid.py --report-only --out "$OUT/all.json" --write-results docs/results.md \
  --command "bash benchmarks/run_mss_minigrid_table.sh"
