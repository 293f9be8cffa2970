#!/usr/bin/env bash
# The simulated data behind the issue-5 and issue-6 figures in benchmarks/RESULTS.md (from the session of
# 2026-12-17 on): 14 training worlds and 4 held-out ones. ~20 min on 2 cores.
#     bash scripts/make_data.sh DIR      # DIR/train/log*, DIR/heldout/log{C2,D,E,F}
# TRAIN_INATTENTIVE=F makes that fraction of the training worlds' people walk on without avoiding the robot
# (`sogm simulate --inattentive`, as in the navigation benchmark's crowds); the held-out worlds stay as they are.
set -euo pipefail
dir=${1:?usage: make_data.sh DIR}
sogm=${SOGM:-$(dirname "$0")/../.venv/bin/sogm}
make_log() {  # out seed sessions frames crowd [gt]
    [ -e "$1/.done" ] && return
    rm -rf "$1"
    "$sogm" simulate --out "$1" --seed "$2" --sessions "$3" --frames "$4" --crowd "$5" --inattentive "$inattentive" \
        --quiet
    "$sogm" annotate "$1" --workers 2 --quiet
    "$sogm" sogm-labels "$1" >/dev/null
    [ "${6:-}" = gt ] && "$sogm" sogm-labels "$1" --source gt >/dev/null
    touch "$1/.done"
    echo "$1 done"
}
inattentive=${TRAIN_INATTENTIVE:-0}
make_log "$dir/train/logA2" 10 4 120 MEDIUM
make_log "$dir/train/logB2" 11 3 120 HIGH
crowds=(MEDIUM HIGH LOW HIGH MEDIUM HIGH MEDIUM HIGH LOW HIGH MEDIUM HIGH)
for i in $(seq 0 11); do
    make_log "$dir/train/logG$i" $((20 + i)) 3 120 "${crowds[$i]}"
done
# held out: worlds (seeds) never trained on; evaluated against simulator truth
inattentive=0
make_log "$dir/heldout/logC2" 12 2 100 MEDIUM gt
make_log "$dir/heldout/logD" 13 3 100 HIGH gt
# added in the session of 2026-12-17 (second): more held-out frames, at the two other crowd levels
make_log "$dir/heldout/logE" 14 3 150 LOW gt
make_log "$dir/heldout/logF" 15 3 150 MEDIUM gt
