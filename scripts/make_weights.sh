#!/usr/bin/env bash
# The shipped weights sogm/weights/small.pt (`sogm run --weights small`), rebuilt from scratch:
#     bash scripts/make_weights.sh DATA OUT [MINUTES]
# DATA is make_data.sh's folder (built here where missing). The `small` preset trains on the 14 training worlds
# (DATA/train), best.pt is chosen on their s03_run sessions against the annotation's labels (no simulator truth),
# and the run is scored on the 4 test worlds (DATA/test, never used to choose anything) against the simulator's
# truth, beside the baselines. The file keeps that score ("about") and sogm/weights/small.json repeats it.
# The run stops at 1137 steps, what the main job's 15 minutes of training reached on a quiet 2-core CPU (MINUTES,
# default 60, is only a cap). On a 2-core CPU: make_data ~25 min, training ~15 min, scoring ~8 min.
set -euo pipefail
data=${1:?usage: make_weights.sh DATA OUT [MINUTES]}
out=${2:?usage: make_weights.sh DATA OUT [MINUTES]}
minutes=${3:-60}
here=$(cd "$(dirname "$0")/.." && pwd)
sogm=${SOGM:-$here/.venv/bin/sogm}
bash "$here/scripts/make_data.sh" "$data"
train=("$data"/train/logA2 "$data"/train/logB2 "$data"/train/logG{0..11})
resume=()
[ -e "$out/run/checkpoints/last.pt" ] && resume=(--resume)
"$sogm" train "${train[@]}" --preset small --out "$out/run" --max-steps 1137 --max-minutes "$minutes" --seed 0 \
    --val-sessions s03_run --workers 1 --processes 2 --no-progress "${resume[@]}"
[ -e "$out/eval_test.json" ] || "$sogm" eval "$out/run" "$data"/test/logT{0..3} --json "$out/eval_test.json"
"$here/.venv/bin/python" - "$out" <<'PY'
import json, sys
from pathlib import Path
out = Path(sys.argv[1])
run = json.loads((out / "run" / "summary.json").read_text())
ev = json.loads((out / "eval_test.json").read_text())
hs = ev["horizons_s"]
at = {f"{h:g} s": min(range(len(hs)), key=lambda i: abs(hs[i] - h)) for h in (1.0, 2.0, 3.0, 4.0)}
ap = {m: {k: round(c["dynamic"]["ap"][i], 3) for k, i in at.items()} for m, c in ev["methods"].items()}
about = {"preset": "small", "trained_on": "scripts/make_data.sh train split: 14 simulated worlds (seeds 10, 11, 20-31)",
         "selected_on": "s03_run of the training worlds, against the annotation's labels (no simulator truth)",
         "scored_on": "the test split: 4 simulated worlds (seeds 40-43), every session, against the simulator's truth",
         "trained_steps": run.get("global_step"), "minutes": round(run.get("minutes", 0), 1),
         "test_frames": ev["n_frames"], "test_dynamic_ap": ap, "made_by": "scripts/make_weights.sh"}
(out / "about.json").write_text(json.dumps(about, indent=2) + "\n")
PY
"$sogm" export "$out/run" "$here/sogm/weights/small.pt" --about "$out/about.json"
cp "$out/about.json" "$here/sogm/weights/small.json"
