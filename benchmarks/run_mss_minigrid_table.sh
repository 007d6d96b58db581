#!/bin/bash
# MSS on the MiniGrid protocol at the SFL rows' budget: 120K env steps per run, no time cap,
# seeds 0..4 (ENVS, default FourRoom only). Two lanes (seeds 0 2 and 1 3 4) run side by side on the 2-core dev box
# (each with one torch thread, each writing its own JSON); the lanes' runs are then merged
# and the MSS rows of docs/results.md rewritten from them. Rerunning resumes.
set -euo pipefail
cd "$(dirname "$0")/.."
ENVS=${ENVS:-fourroom}
OUT=${OUT:-runs/mss_v2}
mkdir -p "$OUT"
python benchmarks/mss_minigrid.py --envs $ENVS --seeds 0 2 --steps 120000 --time-budget 1e9 --resume --out "$OUT/lane_a.json" &
python benchmarks/mss_minigrid.py --envs $ENVS --seeds 1 3 4 --steps 120000 --time-budget 1e9 --resume --out "$OUT/lane_b.json"
wait
python - "$OUT" <<'PY'
import json, sys
from pathlib import Path
out = Path(sys.argv[1])
runs = [r for f in ("lane_a.json", "lane_b.json") if (out / f).exists() for r in json.loads((out / f).read_text())]
(out / "all.json").write_text(json.dumps(sorted(runs, key=lambda r: (r["env"], r["seed"])), indent=1))
PY
python benchmarks/mss_minigrid.py --report-only --out "$OUT/all.json" --write-results docs/results.md \
  --command "bash benchmarks/run_mss_minigrid_table.sh"
